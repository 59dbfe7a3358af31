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
              value: tls/ca.crt
            - name: VLNGPT_TLS_DOMAIN
              value: vlngpt
          volumeMounts:
            - name: tls
              mountPath: /var/lib/vlngpt/tls
              readOnly: true
      volumes:
        - name: tls
          secret:
            secretName: vlngpt-tls
