apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: replay
spec:
  template:
    spec:
      containers:
        - name: replay
          env:
            - name: VLNGPT_TLS_CERT
              value: tls/tls.crt
            - name: VLNGPT_TLS_KEY
              value: tls/tls.key
            - name: VLNGPT_TLS_CA
              value: tls/ca.crt
          volumeMounts:
            - name: tls
              mountPath: /var/lib/vlngpt/tls
              readOnly: true
      volumes:
        - name: tls
          secret:
            secretName: vlngpt-tls
