# The run configuration, read by every container as environment variables (envFrom) and
# used in their arguments as $(NAME). VLNGPT_REPLAY_ENDPOINTS must list one address per
# replay replica: change it together with the replay StatefulSet's replica count.
apiVersion: v1
kind: ConfigMap
metadata:
  name: vlngpt-config
data:
  VLNGPT_REPLAY_ENDPOINTS: "replay-0.replay:50051,replay-1.replay:50051"
  VLNGPT_LEARNER_ENDPOINT: "learner:50061"
  # Text encoder: auto (MiniLM when the image has it, else hash), minilm or hash.
  VLNGPT_ENCODER: "auto"
  # Beyond the seed paper: embed the instruction as this many ordered clause vectors
  # (0: one vector of the whole instruction, the paper's). The same for every container.
  VLNGPT_INSTRUCTION_CLAUSES: "0"
  # Policy size for pre-training: tiny, small or paper.
  VLNGPT_PRESET: "small"
  VLNGPT_PRETRAIN_ITERATIONS: "3000"
  VLNGPT_ONLINE_ITERATIONS: "20000"
  VLNGPT_ONLINE_BATCH_SIZE: "32"
  VLNGPT_PUBLISH_EVERY: "5"
  VLNGPT_MAX_POLICY_LAG: "2"
  VLNGPT_SEED_TRAJECTORIES: "500"
  # Share of each online batch drawn from the train split's demonstrations (the rest from replay).
  VLNGPT_DEMO_SHARE: "0.5"
  VLNGPT_CHECKPOINT_EVERY: "200"
  # Steps between evaluations, in pre-training (SAP accuracy) and online (greedy rollouts).
  VLNGPT_EVAL_EVERY: "1000"
  VLNGPT_EVAL_EPISODES: "200"
  VLNGPT_DEVICE: "cpu"
  VLNGPT_ACTOR_SLOTS: "16"
  VLNGPT_REPLAY_CAPACITY: "200000"
  VLNGPT_REPLAY_SYNC: "100ms"
  VLNGPT_LOG: "info"
