apiVersion: apps/v1
kind: Deployment
metadata:
  name: mmrnet
spec:
  template:
    spec:
      containers:
        - name: mmrnet
          env:
            - name: MMRNET_MODEL_PATH
              value: /models/mmrnet_default.onnx # CHANGE: the model file on the volume
          volumeMounts:
            - name: models
              mountPath: /models
              readOnly: true
      volumes:
        - name: models
          persistentVolumeClaim:
            claimName: mmrnet-models
            readOnly: true
