# Replaces the HPA's CPU metric (a list without merge key: the whole list is replaced).
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: mmrnet
spec:
  metrics:
    - type: Pods
      pods:
        metric:
          name: mmrnet_requests_in_flight
        target:
          # The gauge counts every HTTP request, the scrape of /metrics itself included (1).
          # 3 per pod: the one being inferred, about one waiting, the scrape. The queue holds
          # MMRNET_MAX_QUEUE (8) before 503s, so this scales out well before rejections.
          type: AverageValue
          averageValue: "3"
