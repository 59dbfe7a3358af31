apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: learner
spec:
  template:
    spec:
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      initContainers:
        - name: pretrain
          resources:
            requests:
              cpu: "4"
              memory: 24Gi
            limits:
              memory: 48Gi
              nvidia.com/gpu: 1
      containers:
        - name: learner
          resources:
            requests:
              cpu: "4"
              memory: 24Gi
            limits:
              memory: 48Gi
              nvidia.com/gpu: 1
