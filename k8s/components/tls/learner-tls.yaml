apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: learner
spec:
  template:
    spec:
      containers:
        - name: learner
          env:
            - name: VLNGPT_TLS_CERT
              value: /etc/vlngpt/tls/tls.crt
            - name: VLNGPT_TLS_KEY
              value: /etc/vlngpt/tls/tls.key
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
