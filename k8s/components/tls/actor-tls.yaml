apiVersion: apps/v1
kind: Deployment
metadata:
  name: actor
spec:
  template:
    spec:
      containers:
        - name: actor
          env:
            - name: VLNGPT_TLS_CA
              value: /etc/vlngpt/tls/ca.crt
          volumeMounts:
            - name: tls
              mountPath: /etc/vlngpt/tls
              readOnly: true
      volumes:
        - name: tls
          secret:
            secretName: vlngpt-tls
