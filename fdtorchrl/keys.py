"""Every TensorDict key fdtorchrl reads or writes, spelled once.

Nothing else in the library types a key string: modules import these names.
Nested keys are tuples, as in TorchRL.
"""

# Environment.
OBS = "observation"  # a vector [*B, D], or a TensorDict of named entries (fdtorchrl.observations)
# Entries of a multi-modal observation (LeRobot's feature names, "observation." dropped, dots as nesting).
STATE = "state"  # ("observation", "state"): proprioception, float32 [*B, S] (LeRobot: observation.state)
IMAGES = "images"  # ("observation", "images", camera): uint8 [*B, 3, H, W] (LeRobot: observation.images.<camera>)
TASK = "task"  # ("observation", "task"): the instruction, one str per sample (LeRobot: task)
ENV_STATE = "environment_state"  # ("observation", "environment_state") (LeRobot: observation.environment_state)
PRIVILEGED = "privileged_state"  # the simulator's full state, for scripted teachers; the policy never reads it
RENDER = "render"  # [*B, 1] bool, written by the deployed policy: the next observation is read (a decision)
ACTION = "action"
REWARD = "reward"
DONE = "done"
TERMINATED = "terminated"
TRUNCATED = "truncated"
SUCCESS = "success"
STEP_COUNT = "step_count"
NEXT = "next"

# Steered policy.
NOISE = "noise"  # the noise w that produced the current action chunk, [*B, H, A]
ACTION_CHUNK = "action_chunk"  # the chunk the base produced from NOISE, [*B, H, A]
CHUNK_START = "chunk_start"  # True on the step where a new chunk was sampled
PROPOSED_ACTION = "proposed_action"  # the policy's action before any operator takeover
BASE_FEATURES = "base_features"  # the base's detached features of the observation, [*B, F] (base.features)

# Per-env deployment state, carried from step to step in the tensordict (declared by
# fdtorchrl.envs.deployment.deployment_primer, so it survives any collector or worker).
CHUNK_OFFSET = "chunk_offset"  # actions of the current chunk already played, [*B, 1]
TAKEOVER_LEFT = "takeover_left"  # steps the operator still holds control, [*B, 1]
TAKEOVER_AT = "takeover_at"  # the step a RandomStepGate takes over at in this episode, [*B, 1]

# Operator.
EXPERT_ACTION = "expert_action"  # what the operator would do at this step
INTERVENED = "intervened"  # True where the operator's action was executed
TIMESTAMP = "timestamp"  # wall-clock time (s since the epoch, float64) when the step's action was chosen

# Chunked training data.
EXPERT_CHUNK = "expert_chunk"  # a*: H executed expert actions, [*B, H, A]
NOISE_TARGET = "noise_target"  # w*: inverted noise, [*B, H, A]
RECON_ERROR = "recon_error"  # action MSE of sample(s, w*) vs a*
KEEP = "keep"  # inversion accepted the chunk (recon error under threshold)
FUTURE_OBS = "future_observation"  # the observation H steps after the chunk's start (world-action models)
VALUE = "value"  # discounted success-to-go of a demo chunk, gamma ** (steps to the episode's success)
EPISODE = "episode"
STEP = "step"

# Residual-DAgger.
BASE_CHUNK = "base_chunk"  # the base's chunk the residual corrects, [*B, H, A]
RESIDUAL_TARGET = "residual_target"  # expert chunk - base chunk, [*B, H, A]

# Losses.
LOSS_NOISE = "loss_noise"  # FlowDAgger: ||pi_w(s) - w*||^2
LOSS_RESIDUAL = "loss_residual"  # Residual-DAgger: ||delta(s, a_base) - (a* - a_base)||^2
LOSS_GENERATIVE = "loss_generative"  # SFT / LoRA-DAgger: the base family's own training loss on a trained copy

# Inversion diagnostics (per chunk).
INV_RESIDUAL = "inv_residual"  # max over steps of the per-step residual |g(x) - x| (NaN: no per-step solve)
INV_CONTRACTION = "inv_contraction"  # max over steps of the residual ratio; >= 1: not contracting
INV_CONVERGED = "inv_converged"  # every step met the solver's tolerance (or contracted, without one)
INV_NFE = "inv_nfe"  # velocity evaluations spent on the chunk
NOISE_SQ_NORM = "noise_sq_norm"  # ||w*||^2 / d; ~1 for a typical N(0, I) draw
INV_ATYPICAL = "inv_atypical"  # the chunk needed atypical noise: its target is the best typical one instead

# Replay buffers (TorchRL's names).
INDEX = "index"  # row index a TorchRL replay buffer writes into what it stores and samples
BUFFER_IDS = (INDEX, "buffer_ids")  # which of DualReplayBuffer's buffers a sampled row came from (0: interventions)
