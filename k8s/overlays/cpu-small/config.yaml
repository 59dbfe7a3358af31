apiVersion: v1
kind: ConfigMap
metadata:
  name: vlngpt-config
data:
  VLNGPT_PRESET: "small"
  VLNGPT_PRETRAIN_ITERATIONS: "3000"
  VLNGPT_ONLINE_ITERATIONS: "5000"
  VLNGPT_DEVICE: "cpu"
  VLNGPT_ACTOR_SLOTS: "16"
