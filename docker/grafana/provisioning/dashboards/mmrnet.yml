# Grafana dashboard provisioning (mounted at /etc/grafana/provisioning/dashboards).
# Loads every JSON file in /etc/grafana/dashboards (docker/grafana/dashboards in the repo)
# into the "MMRNet" folder. Edits made in the UI are not saved back: change the JSON file.
apiVersion: 1

providers:
  - name: mmrnet
    orgId: 1
    folder: MMRNet
    type: file
    disableDeletion: true
    allowUiUpdates: false
    updateIntervalSeconds: 30
    options:
      path: /etc/grafana/dashboards
      foldersFromFilesStructure: false
