"""Deprecated alias: clip storage and training windows moved to three modules.

:mod:`~torchrl_riskworld.data.clip_dataset` (``ClipDataset``), :mod:`~torchrl_riskworld.data.windows`
(``build_windows``, ``WindowTransform``, ``observation_windows``) and
:mod:`~torchrl_riskworld.data.frame_storage`
(``WindowSampler``, ``window_index``, the ``INFO_*`` bookkeeping). Kept for one release.
"""

import warnings

from torchrl_riskworld.data.clip_dataset import ClipDataset, iterate_windows
from torchrl_riskworld.data.clip_format import find_clips
from torchrl_riskworld.data.frame_storage import (
    CLIP_INFO,
    INFO_BEHAVIOR_END,
    INFO_BEHAVIOR_START,
    INFO_CLIP,
    INFO_CLIP_LENGTH,
    INFO_CLIP_START,
    INFO_CRITICAL_FRAME,
    INFO_EVENT_END,
    INFO_EVENT_START,
    INFO_FRAME_INDEX,
    INFO_HAS_EVENT,
    INFO_RISK_SLOT,
    INFO_SCENARIO_TYPE,
    SAMPLER_STATE_FILE,
    WindowSampler,
    window_index,
)
from torchrl_riskworld.data.windows import WindowTransform, build_windows, observation_windows

__all__ = [
    "CLIP_INFO",
    "INFO_BEHAVIOR_END",
    "INFO_BEHAVIOR_START",
    "INFO_CLIP",
    "INFO_CLIP_LENGTH",
    "INFO_CLIP_START",
    "INFO_CRITICAL_FRAME",
    "INFO_EVENT_END",
    "INFO_EVENT_START",
    "INFO_FRAME_INDEX",
    "INFO_HAS_EVENT",
    "INFO_RISK_SLOT",
    "INFO_SCENARIO_TYPE",
    "SAMPLER_STATE_FILE",
    "ClipDataset",
    "WindowSampler",
    "WindowTransform",
    "build_windows",
    "find_clips",
    "iterate_windows",
    "observation_windows",
    "window_index",
]

warnings.warn(
    "torchrl_riskworld.data.clips is deprecated: import ClipDataset from "
    "torchrl_riskworld.data.clip_dataset, "
    "build_windows / WindowTransform / observation_windows from torchrl_riskworld.data.windows, and "
    "WindowSampler / window_index / INFO_* from torchrl_riskworld.data.frame_storage",
    DeprecationWarning,
    stacklevel=2,
)
