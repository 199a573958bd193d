apiVersion: 1
providers:
  - name: forewarn
    folder: FOREWARN
    type: file
    disableDeletion: true
    allowUiUpdates: false
    options:
      path: /etc/grafana/dashboards
      foldersFromFilesStructure: false
