apiVersion: v1
kind: ConfigMap
metadata:
  name: vlngpt-config
data:
  # one address per replay replica
  VLNGPT_REPLAY_ENDPOINTS: "replay-0.replay:50051,replay-1.replay:50051,replay-2.replay:50051,replay-3.replay:50051"
  VLNGPT_PRESET: "paper"
  VLNGPT_PRETRAIN_ITERATIONS: "20000"
  VLNGPT_ONLINE_ITERATIONS: "100000"
  VLNGPT_ONLINE_BATCH_SIZE: "64"
  VLNGPT_DEVICE: "cuda"
  VLNGPT_ENCODER: "minilm"
