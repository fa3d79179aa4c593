"""Every TensorDict key of the library, and the glossary of dimension letters (:data:`DIMENSION_LETTERS`).

Key names live here and nowhere else: modules are wired to them in :func:`torchrl_riskworld.make_riskworld`,
and the loss takes them through its ``_AcceptedKeys`` so that users can rename them with ``set_keys``.
Units: [m], [m/s], [m/s²], radians and seconds unless a name says frames; the reference is docs/schema.md.

Examples:
    >>> OBJECT_STATE, DIMENSION_LETTERS["N"]
    (('objects', 'state'), 'candidate objects')
"""

#: The dimension letters used in every ``Shapes:`` docstring section and reshape comment.
DIMENSION_LETTERS = {
    "B": "batch (any number of leading dimensions, written *B)",
    "K": "history frames (the current frame is the last one)",
    "N": "candidate objects",
    "H": "rollout steps (k = 1..H, one frame each)",
    "D": "hidden width (token, belief)",
    "Z": "stochastic state size",
    "F": "per-object (F_obj) or ego (F_ego) input features",
    "C": "image channels",
}

# --- inputs: candidates at the current frame t ---------------------------------------------
OBJECTS = "objects"
OBJECT_STATE = (OBJECTS, "state")  # [*B, N, F_obj] ego-relative state at t
OBJECT_HISTORY = (OBJECTS, "history")  # [*B, N, K, F_obj] same features over the K frames
OBJECT_HISTORY_MASK = (OBJECTS, "history_mask")  # [*B, N, K] bool, frame observed
OBJECT_MASK = (OBJECTS, "mask")  # [*B, N] bool, candidate valid at t (ν)
OBJECT_BOX = (OBJECTS, "box")  # [*B, N, 4] current 2D box [px], x1 y1 x2 y2
OBJECT_ID = (OBJECTS, "id")  # [*B, N] int64, stable actor id within the clip

# --- inputs: ego motion ---------------------------------------------------------------------
EGO = "ego"
EGO_STATE = (EGO, "state")  # [*B, F_ego]
EGO_HISTORY = (EGO, "history")  # [*B, K, F_ego]
EGO_HISTORY_MASK = (EGO, "history_mask")  # [*B, K] bool, frame observed (False before the clip start)
# Ego actions over the H future steps, read only by an action-conditioned rollout (action_dim > 0):
# a decision of the agent, not an observation of the future. Layout: EGO_ACTION_FIELDS.
EGO_FUTURE_ACTION = (EGO, "future_action")  # [*B, H, A]

# --- inputs: pixels and cached backbone features ---------------------------------------------
VIDEO = "video"  # [*B, K, C, Hpx, Wpx] uint8, optional raw frames
FEATURES = "features"
SCENE_FEATURE = (FEATURES, "scene")  # [*B, D_v] s_t
OBJECT_FEATURE = (FEATURES, "objects")  # [*B, N, D_v] v_t^i

SCENARIO_TYPE = "scenario_type"  # [*B] int64, index into SCENARIO_TYPES

# --- model outputs ---------------------------------------------------------------------------
OBJECT_TOKEN = (OBJECTS, "token")  # [*B, N, D] relation-aware token x̃

RSSM = "rssm"
BELIEF = (RSSM, "belief")  # [*B, N, H, D] deterministic h_1..h_H
STATE = (RSSM, "state")  # [*B, N, H, Z] stochastic z_1..z_H
PRIOR_MEAN = (RSSM, "prior_mean")  # [*B, N, Z] p(z_0 | h_init)
PRIOR_STD = (RSSM, "prior_std")  # [*B, N, Z]
POSTERIOR_MEAN = (RSSM, "posterior_mean")  # [*B, N, Z] q(z_0 | h_init, x̃)
POSTERIOR_STD = (RSSM, "posterior_std")  # [*B, N, Z]
# Written in training mode only, by a model trained with prior_training="filtered"
# (modules.filtered_rollout): the step-wise distributions of the path that filters the logged future.
STEP_PRIOR_MEAN = (RSSM, "step_prior_mean")  # [*B, N, H, Z] p(z_k | h_{k-1}), k = 1..H
STEP_PRIOR_STD = (RSSM, "step_prior_std")  # [*B, N, H, Z]
STEP_POSTERIOR_MEAN = (RSSM, "step_posterior_mean")  # [*B, N, H, Z] q(z_k | h_{k-1}, o_{t+k})
STEP_POSTERIOR_STD = (RSSM, "step_posterior_std")  # [*B, N, H, Z]
# Latent overshooting (overshooting = D > 0): [..., k-1, d-2, :] is p(z_k | h_{k-d}), the prior rolled
# open-loop d steps from the filtered h_{k-d}, d = 2..D (mean 0, std 1 where k < d: no such start).
OVERSHOOT_PRIOR_MEAN = (RSSM, "overshoot_prior_mean")  # [*B, N, H, D - 1, Z]
OVERSHOOT_PRIOR_STD = (RSSM, "overshoot_prior_std")  # [*B, N, H, D - 1, Z]

PRED = "pred"
RISK_LOGIT = (PRED, "risk_logit")  # [*B, N] logit of r_t^i
PRED_XY = (PRED, "xy")  # [*B, N, H, 2] ego-relative future position [m]
PRED_DIST = (PRED, "dist")  # [*B, N, H] future distance [m]
CURVE_LOGIT = (PRED, "curve_logit")  # [*B, N, H] logit of the temporal risk R_{t+k}
MIN_DIST = (PRED, "min_dist")  # [*B, N] min_k of PRED_DIST [m]
TTR = (PRED, "ttr")  # [*B, N] time-to-risk [s]; NaN where the curve never crosses
# Rollout uncertainty (modules.uncertainty.SampledRollouts): statistics over S rollouts sampled from
# the posterior at k = 0 and the prior afterwards; std is the population std (0 for S = 1).
RISK_MEAN = (PRED, "risk_mean")  # [*B, N] mean over samples of σ(r_t^i)
RISK_STD = (PRED, "risk_std")  # [*B, N] std over samples of σ(r_t^i)
MIN_DIST_MEAN = (PRED, "min_dist_mean")  # [*B, N] [m]
MIN_DIST_STD = (PRED, "min_dist_std")  # [*B, N] [m]
TTR_MEAN = (PRED, "ttr_mean")  # [*B, N] [s], over the samples whose curve crosses γ_ttr; NaN if none does
TTR_STD = (PRED, "ttr_std")  # [*B, N] [s], same samples; NaN if none crosses
TTR_CROSSED = (PRED, "ttr_crossed")  # [*B, N] fraction of samples whose curve crosses γ_ttr, in [0, 1]

# --- the imagination env of rl.model_based: every candidate rolled forward under the agent's actions ---
IMAGINATION = "imagination"
IMAGINED_BELIEF = (IMAGINATION, "belief")  # [*B, N, D_h] h_k of every candidate (0 for padding)
IMAGINED_BELIEF_SUM = (IMAGINATION, "belief_sum")  # [*B, N, D_h] Σ_{j=1..k} h_j, for the pooled risk
IMAGINED_STEP = (IMAGINATION, "step")  # [*B, 1] int64, k (0 at reset)
IMAGINED_EGO_SPEED = (IMAGINATION, "ego_speed")  # [*B, 1] [m/s], ego speed at t+k
IMAGINED_EGO_HEADING = (IMAGINATION, "ego_heading")  # [*B, 1] [rad], ego heading at t+k relative to t
IMAGINED_PROGRESS = (IMAGINATION, "progress")  # [*B, 1] [m], distance the ego drove during step k
IMAGINED_XY = (IMAGINATION, "xy")  # [*B, N, 2] [m], actor minus ego at t+k in the ego frame at t
IMAGINED_DIST = (IMAGINATION, "dist")  # [*B, N] [m]
IMAGINED_CURVE = (IMAGINATION, "curve")  # [*B, N] σ(R̂_{t+k}) in [0, 1]
IMAGINED_RISK = (IMAGINATION, "risk")  # [*B, N] σ(f_pool(mean_{j≤k} h_j)) in [0, 1]
IMAGINED_CONTACT = (IMAGINATION, "contact")  # [*B, N] bool, decoded box overlaps the ego's
IMAGINED_FOOTPRINT = (IMAGINATION, "footprint")  # [*B, N, 3] length, width [m], heading at t [rad]
IMAGINED_EGO_XY = (IMAGINATION, "ego_xy")  # [*B, 2] [m], ego position at t+k in the ego frame at t
# [*B, N, 4] x, y [m] of actor minus ego at t and the actor's own velocity vx, vy [m/s], ego frame at t: the
# start of the kinematic decoding's prior
IMAGINED_ACTOR_MOTION = (IMAGINATION, "actor_motion")
IMAGINED_COMMANDS = (
    IMAGINATION,
    "commands",
)  # [*B, C, A] ego action imagined for each env command (rl.policy)

# --- window bookkeeping (written by the data pipeline, read by evaluation) --------------------
WINDOW = "window"
WINDOW_CLIP = (WINDOW, "clip")  # [B] int64, index of the window's clip in the dataset
WINDOW_FRAME = (WINDOW, "frame")  # [B] int64, the clip frame number t (keys.CLIP_FRAME at t)
WINDOW_FRAME_INDEX = (WINDOW, "frame_index")  # [B] int64, 0-based index of t in its clip
WINDOW_CRITICAL_FRAME = (WINDOW, "critical_frame")  # [B] int64, the clip's critical frame, -1 if none
WINDOW_ANCHOR = (WINDOW, "anchor")  # [B] int64, flat storage index of frame t (sampler info)
WINDOW_VALID = (WINDOW, "valid")  # [B, K+H] bool, frame t-K+1+j lies inside the clip (sampler info)

# --- online use (rl.env, rl.transforms): a live env's observation and the risk monitor ----------
# The env observes the candidates at t in OBJECT_STATE / OBJECT_MASK / OBJECT_ID and EGO_STATE, and the
# same frame in the world frame (right-handed, as clips are stored), which RiskMonitor keeps as history.
# Their leaves are named "ego_state" / "object_state", never "ego" / "objects": tensordict's in-place
# apply_(fn, other, default=None), which TorchRL's batched envs run on a partial reset, fills a sub-tensordict
# missing from `other` with an empty copy of the *parent*, so a nested leaf named like one of the parent's
# sub-tensordicts receives a TensorDict instead of None (docs/rl.md, "Batched envs and partial resets").
WORLD = "world"
WORLD_EGO = (WORLD, "ego_state")  # [*B, 8] the ego at t, fields WORLD_EGO_FIELDS
WORLD_OBJECTS = (WORLD, "object_state")  # [*B, N, 8] candidates at t (OBJECT_ID's slots), WORLD_OBJECT_FIELDS
CRASHED = "crashed"  # [*B] bool, the ego has collided (highway-env's flag, one step after the first contact)
MONITOR = "monitor"
MONITOR_RISK = (MONITOR, "risk")  # [*B, N] σ(r_t^i) in [0, 1]; 0 for padding, 1 where unknown
MONITOR_TTR = (MONITOR, "ttr")  # [*B, N] time-to-risk [s]; the fill (+inf) if never crossed or padding
MONITOR_MIN_DIST = (MONITOR, "min_dist")  # [*B, N] predicted minimum distance [m]; the fill for padding
MONITOR_FLAG = (MONITOR, "flag")  # [*B, N] bool, σ(r_t^i) >= η on a scored candidate, or unknown
MONITOR_TOP_ACTOR = (MONITOR, "top_actor")  # [*B] int64, id of the riskiest flagged scored candidate, or -1
MONITOR_UNKNOWN = (MONITOR, "unknown")  # [*B, N] bool, an observed object the monitor could not score
MONITOR_VALID = (MONITOR, "valid")  # [*B] bool, every observed object was scored from trusted input
MONITOR_FAULTS = (MONITOR, "faults")  # [*B] int64, untrusted inputs and unscored objects at this step
MONITOR_RISK_STD = (
    MONITOR,
    "risk_std",
)  # [*B, N] spread of σ(r_t^i) over sampled rollouts (SampledRollouts models only); 0 for padding

# --- training targets (never read at inference; a prior_training="filtered" model in training mode
# reads TARGET_XY and FUTURE_MASK as its filter's observations) ------------------------------------
TARGET = "target"
TARGET_RISK = (TARGET, "risk")  # [*B, N] y_t^i in {0, 1}
TARGET_XY = (TARGET, "xy")  # [*B, N, H, 2] [m]
TARGET_DIST = (TARGET, "dist")  # [*B, N, H] [m]
TARGET_CURVE = (TARGET, "curve")  # [*B, N, H] R*_{t+k} in [0, 1]
FUTURE_MASK = (TARGET, "future_mask")  # [*B, N, H] bool, future step logged

# --- the feature layouts (the last dimension F) ----------------------------------------------
#: Categories of the one-hot part of an object state, in order.
#: New categories are appended, so that stored category indices keep their meaning.
OBJECT_CATEGORIES = ("car", "truck", "pedestrian", "obstacle", "motorcycle", "bicycle")
#: Fields of ``OBJECT_STATE`` / ``OBJECT_HISTORY``, in the ego frame at t (x forward, y left).
OBJECT_STATE_FIELDS = (
    "x",  # [m]
    "y",  # [m]
    "vx",  # [m/s]
    "vy",  # [m/s]
    "cos_heading",
    "sin_heading",
    "length",  # [m]
    "width",  # [m]
) + tuple(f"is_{name}" for name in OBJECT_CATEGORIES)
#: Fields of ``EGO_STATE`` / ``EGO_HISTORY``.
EGO_STATE_FIELDS = (
    "speed",  # [m/s]
    "acceleration",  # [m/s²], longitudinal
    "yaw_rate",  # [rad/s]
)
#: Fields of ``EGO_FUTURE_ACTION`` (what an ego does over one step, as logged clips record it).
EGO_ACTION_FIELDS = (
    "acceleration",  # [m/s²], longitudinal
    "yaw_rate",  # [rad/s]
)
#: Fields of ``WORLD_EGO`` (world frame at t, as ``CLIP_EGO_*`` store them).
WORLD_EGO_FIELDS = (
    "x",  # [m]
    "y",  # [m]
    "heading",  # [rad]
    "speed",  # [m/s]
    "acceleration",  # [m/s²], longitudinal
    "yaw_rate",  # [rad/s]
    "length",  # [m]
    "width",  # [m]
)
#: Fields of ``WORLD_OBJECTS`` (world frame at t, as ``CLIP_ACTOR_*`` store them).
WORLD_OBJECT_FIELDS = (
    "x",  # [m]
    "y",  # [m]
    "heading",  # [rad]
    "vx",  # [m/s]
    "vy",  # [m/s]
    "length",  # [m]
    "width",  # [m]
    "category",  # index into OBJECT_CATEGORIES, stored as a float
)
#: Values of ``SCENARIO_TYPE``, in order (RiskBench's four types).
SCENARIO_TYPES = ("interactive", "collision", "obstacle", "non-interactive")
#: Values of a ``perception`` option: ``"camera"`` reads a clip's detections (ground truth when it has none),
#: ``"oracle"`` ground truth (data.perception).
PERCEPTIONS = ("camera", "oracle")

#: Keys a model must never read at inference (eval mode, imagination): they carry the logged future.
TARGET_KEYS = (TARGET_RISK, TARGET_XY, TARGET_DIST, TARGET_CURVE, FUTURE_MASK)

# --- clips on disk (data.clip_format): one clip = a TensorDict of batch size [T] frames ---------------
# Actors occupy stable slots [M] for the whole clip (slot m is the same actor in every frame);
# world frame, x/y [m], headings [rad] counter-clockwise from +x.
CLIP_FRAME = "frame"  # [T] int64, frame number as in the source (consecutive, 20 FPS)
EGO_TRACK = "ego_track"
CLIP_EGO_XY = (EGO_TRACK, "xy")  # [T, 2] [m]
CLIP_EGO_HEADING = (EGO_TRACK, "heading")  # [T] [rad]
CLIP_EGO_SPEED = (EGO_TRACK, "speed")  # [T] [m/s]
CLIP_EGO_ACCELERATION = (EGO_TRACK, "acceleration")  # [T] [m/s²], longitudinal
CLIP_EGO_YAW_RATE = (EGO_TRACK, "yaw_rate")  # [T] [rad/s]
CLIP_EGO_LENGTH = (EGO_TRACK, "length")  # [T] [m]
CLIP_EGO_WIDTH = (EGO_TRACK, "width")  # [T] [m]
ACTORS = "actors"
CLIP_ACTOR_ID = (ACTORS, "id")  # [T, M] int64, the slot's actor id (constant over T)
CLIP_ACTOR_PRESENT = (
    ACTORS,
    "present",
)  # [T, M] bool, actor recorded in this frame (ground truth, every actor)
CLIP_ACTOR_XY = (ACTORS, "xy")  # [T, M, 2] [m]
CLIP_ACTOR_HEADING = (ACTORS, "heading")  # [T, M] [rad]
CLIP_ACTOR_VELOCITY = (ACTORS, "velocity")  # [T, M, 2] [m/s], world frame
CLIP_ACTOR_LENGTH = (ACTORS, "length")  # [T, M] [m]
CLIP_ACTOR_WIDTH = (ACTORS, "width")  # [T, M] [m]
CLIP_ACTOR_CATEGORY = (ACTORS, "category")  # [T, M] int64, index into OBJECT_CATEGORIES
CLIP_ACTOR_BOX = (ACTORS, "box")  # [T, M, 4] [px], x1 y1 x2 y2 in the frame's image
CLIP_ACTOR_BOX_VISIBLE = (ACTORS, "box_visible")  # [T, M] bool, box inside the image
# Perception (optional; data.perception): what a front camera detects. Absent = oracle perception.
CLIP_ACTOR_DETECTED = (
    ACTORS,
    "detected",
)  # [T, M] bool, actor detected in this frame (a perception candidate)
CLIP_ACTOR_OBSERVED_XY = (
    ACTORS,
    "observed_xy",
)  # [T, M, 2] [m], detected position (with noise), 0 where undetected
CLIP_ACTOR_OBSERVED_VELOCITY = (
    ACTORS,
    "observed_velocity",
)  # [T, M, 2] [m/s], detected velocity (with noise)
CLIP_RGB = "rgb"  # [T, Hpx, Wpx, 3] uint8, optional rendered frames (stored in frames.npz)
