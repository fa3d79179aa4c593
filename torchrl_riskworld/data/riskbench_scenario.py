"""One RiskBench scenario folder → a clip in the library's format (:func:`load_riskbench_scenario`).

Reads the paired ego/actor frames, the actors' tracks, the obstacles, the front-camera boxes and the
scenario's metadata entries, converting CARLA's frame to the library's (``riskbench_layout``). Which field
becomes which clip key: ``docs/riskbench.md``, "Field mapping" and "Choices".
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_riskworld import keys
from torchrl_riskworld.data.clip_format import ClipAnnotation, CorruptClipError, validate_clip
from torchrl_riskworld.data.riskbench_layout import (
    FPS,
    ID_MODULO,
    WINDOWED_TYPES,
    RiskBenchMetadata,
    _expect_dict,
    _integer,
    _number,
    _read_json,
    map_of,
    riskbench_split,
    scenario_key,
    split_scenario_key,
)
from torchrl_riskworld.data.riskbench_tracks import (  # vehicle_category re-exported: it was defined here
    _actor_arrays,
    _paired_frames,
    _read_ego,
    _read_obstacles,
    _read_tracks,
    _slot_ids,
    vehicle_category,
)

__all__ = ["load_riskbench_scenario", "vehicle_category"]

# --- one scenario ------------------------------------------------------------------------------


def _scenario_names(scenario_dir: Path, key: str | None) -> tuple[str, str, str]:
    if key is None:
        if scenario_dir.parent.name != "variant_scenario":
            raise ValueError(
                f"{scenario_dir} is not a '{{type}}/{{basic}}/variant_scenario/{{variant}}' folder: "
                "pass scenario_key='<basic>_<variant>'"
            )
        basic, variant = scenario_dir.parent.parent.name, scenario_dir.name
        return basic, variant, scenario_key(basic, variant)
    basic, variant = split_scenario_key(key)
    return basic, variant, key


def _collect_attributes(attributes: dict, path: Path) -> dict[str, dict]:
    groups = {}
    for kind in ("vehicle", "pedestrian", "obstacle", "traffic_light"):
        group = attributes.get(kind, {})
        groups[kind] = _expect_dict(group, str(path), f"'{kind}'")
    return groups


def load_riskbench_scenario(
    scenario_dir: str | os.PathLike,
    scenario_type: str,
    metadata: RiskBenchMetadata | str | os.PathLike,
    *,
    scenario_key: str | None = None,
) -> tuple[TensorDict, ClipAnnotation]:
    """Read one RiskBench scenario into the library's clip format (it passes ``validate_clip``).

    Frames are those with both an ``ego_data`` and an ``actors_data`` file (consecutive). Actors are the
    vehicles (the ego excluded), pedestrians and obstacles, one slot each, ordered by kind then id; traffic
    lights are left out. Positions, headings and rates are converted from CARLA's left-handed frame; boxes
    are matched to actors by id, else by id modulo 65536. The annotation comes from the metadata files.
    Every field, and the choices made: ``docs/riskbench.md``, "Field mapping" and "Choices".

    Args:
        scenario_dir: ``{root}/{type}/{basic}/variant_scenario/{variant}``.
        scenario_type: one of ``keys.SCENARIO_TYPES``.
        metadata: a :class:`~torchrl_riskworld.data.riskbench_layout.RiskBenchMetadata` or the metadata
        folder.
        scenario_key: ``<basic>_<variant>``; inferred from ``scenario_dir`` when it is in the layout.

    Returns:
        The clip (batch size [T], keys ``keys.CLIP_*``, actor keys [T, M, ...]; no ``rgb``) and its
        :class:`~torchrl_riskworld.data.clip_format.ClipAnnotation`.

    Raises:
        FileNotFoundError: a required file or folder is missing (the message names it).
        CorruptClipError: unparsable JSON or JSON beyond ``data.json_io``'s bounds, inconsistent records
            (named), a GT risk actor that is not among the scenario's actors, a scenario missing from the
            metadata (:class:`~torchrl_riskworld.data.riskbench_layout.MissingMetadataError`); input
            outside the layout: a file that is a link out of ``scenario_dir``, a frame name of other digits
            than ASCII, an ``ego_id`` that is no listed vehicle, a behaviour window or impact frame outside
            the recorded frames (``docs/riskbench.md``, "Errors").
    """
    scenario_dir = Path(scenario_dir)
    if scenario_type not in keys.SCENARIO_TYPES:
        raise ValueError(f"scenario_type must be one of {keys.SCENARIO_TYPES}, got {scenario_type!r}")
    if not scenario_dir.is_dir():
        raise FileNotFoundError(f"{scenario_dir}: no such scenario directory")
    basic, variant, key = _scenario_names(scenario_dir, scenario_key)
    meta = metadata if isinstance(metadata, RiskBenchMetadata) else RiskBenchMetadata(metadata)
    where_scenario = f"{scenario_dir} (scenario {key!r})"

    # Metadata first: a scenario without an entry fails before any of its files is read.
    gt_risk = meta.risk_ids(scenario_type, key)
    critical = meta.critical_frame(scenario_type, key)
    window = meta.behavior_window(scenario_type, basic, variant) if scenario_type in WINDOWED_TYPES else None

    attr_path = scenario_dir / "actor_attribute.json"
    attributes, groups, ego_id = _read_attributes(attr_path, scenario_dir)
    frames, ego_files, actor_files, unpaired = _paired_frames(scenario_dir, where_scenario)
    if window is not None:
        _check_window(window, frames, meta.path("behavior", scenario_type), key)

    ego = _read_ego(frames, ego_files, groups["vehicle"].get(str(ego_id)), attr_path, scenario_dir)
    tracks, obstacle_frames = _read_tracks(frames, actor_files, ego_id, groups, attr_path, scenario_dir)
    obstacles = _read_obstacles(
        scenario_dir, scenario_type, groups, attr_path, tracks, obstacle_frames, where_scenario
    )
    slot_ids = _slot_ids(tracks, obstacles)
    actors = _actor_arrays(slot_ids, len(frames), tracks, obstacles, obstacle_frames, groups)
    box, box_visible, unmatched = _read_boxes(scenario_dir / "bbox.json", scenario_dir, frames, slot_ids)
    risk_actor_ids = _match_risk_ids(gt_risk, slot_ids, meta.path("GT_risk", scenario_type), where_scenario)

    extra = _extra(scenario_dir, basic, variant, ego_id, attributes, gt_risk, unmatched, unpaired)
    annotation = _annotation(
        scenario_dir,
        scenario_type,
        key,
        basic,
        risk_actor_ids,
        window,
        critical,
        extra,
        frames,
        where_scenario,
    )
    td = _clip_tensordict(frames, ego, slot_ids, actors, box, box_visible)
    validate_clip(td, annotation, where=where_scenario)
    return td, annotation


def _read_attributes(attr_path: Path, root: Path) -> tuple[dict, dict[str, dict], int]:
    """``actor_attribute.json``: the whole file, its groups by kind and the ego's id, which must be one of
    its vehicles (else the ego's own record in ``actors_data`` would become one of its actors)."""
    attributes = _expect_dict(_read_json(attr_path, root), str(attr_path), "the file")
    groups = _collect_attributes(attributes, attr_path)
    if "ego_id" not in attributes:
        raise CorruptClipError(f"{attr_path}: no 'ego_id'")
    ego_id = _integer(attributes["ego_id"], str(attr_path), "ego_id")
    if str(ego_id) not in groups["vehicle"]:
        raise CorruptClipError(
            f"{attr_path}: ego_id {ego_id} is not one of the vehicles the file lists "
            f"({len(groups['vehicle'])} under 'vehicle')"
        )
    return attributes, groups, ego_id


def _check_window(window: list[int], frames: list[int], path: Path, key: str) -> None:
    # A behaviour window lies inside the recorded frames: one reaching before or past them belongs to another
    # recording (or is forged: [0, 10**30]), and the frames it labels do not exist.
    if not frames[0] <= window[0] <= window[1] <= frames[-1]:
        raise CorruptClipError(
            f"{path} [{key!r}]: behaviour window {window} is not inside the recorded frames "
            f"[{frames[0]}, {frames[-1]}]"
        )


def _extra(
    scenario_dir: Path,
    basic: str,
    variant: str,
    ego_id: int,
    attributes: dict,
    gt_risk: list[int],
    unmatched: set[int],
    unpaired: list[int],
) -> dict:
    """The annotation's ``extra``: where the clip comes from and what did not match."""
    interactor = attributes.get("interactor_id")
    return {
        "basic": basic,
        "variant": variant,
        "source_dir": str(scenario_dir),
        "ego_id": ego_id,
        "interactor_id": interactor if isinstance(interactor, int | str) else None,
        "gt_risk_ids": gt_risk,
        "unmatched_box_ids": sorted(unmatched),
        "unpaired_frames": unpaired,
        "has_rgb": (scenario_dir / "rgb" / "front").is_dir(),
    }


def _annotation(
    scenario_dir: Path,
    scenario_type: str,
    key: str,
    basic: str,
    risk_actor_ids: list[int],
    window: list[int] | None,
    critical: int | None,
    extra: dict,
    frames: list[int],
    where: str,
) -> ClipAnnotation:
    # The clip's annotation: the behaviour window is the event interval, except for a collision: [c, c]
    # with c the impact frame of collision_frame.json (whose actor and type go into `extra`).
    event_interval = window
    if scenario_type == "collision":
        impact, extra["collision_actor_id"], extra["collision_actor_type"] = _read_collision(scenario_dir)
        if not frames[0] <= impact <= frames[-1]:
            raise CorruptClipError(
                f"{scenario_dir / 'collision_frame.json'}: impact frame {impact} is not inside the recorded "
                f"frames [{frames[0]}, {frames[-1]}]"
            )
        event_interval = [impact, impact]
    map_name = map_of(basic)
    try:
        return ClipAnnotation(
            name=key,
            scenario_type=scenario_type,
            risk_actor_ids=risk_actor_ids,
            event_interval=event_interval,
            behavior_window=window,
            critical_frame=critical,
            road_family="carla",
            layout_id=map_name,
            split=riskbench_split(map_name),
            fps=FPS,
            source="riskbench",
            extra=extra,
        )
    except ValueError as err:
        raise CorruptClipError(f"{where}: inconsistent annotation ({err})") from err


def _clip_tensordict(
    frames: list[int], ego: dict, slot_ids: list[int], actors: dict, box: np.ndarray, box_visible: np.ndarray
) -> TensorDict:
    # The clip's tensors, batch size [T]: frame numbers, ego track, actor ids [T, M] and arrays, boxes.
    T, M = len(frames), len(slot_ids)
    td = TensorDict(batch_size=[T])
    td.set(keys.CLIP_FRAME, torch.tensor(frames, dtype=torch.int64))
    for key_name, values in ego.items():
        td.set(key_name, torch.tensor(values, dtype=torch.float32))
    td.set(keys.CLIP_ACTOR_ID, torch.tensor(slot_ids, dtype=torch.int64).reshape(1, M).expand(T, M).clone())
    for key_name, values in actors.items():
        td.set(key_name, torch.from_numpy(values))
    td.set(keys.CLIP_ACTOR_BOX, torch.from_numpy(box))
    td.set(keys.CLIP_ACTOR_BOX_VISIBLE, torch.from_numpy(box_visible))
    return td


def _slots_by_modulo(slot_ids: list[int]) -> dict[int, list[int]]:
    # id % 65536 -> the slots of the actors with that 16-bit id (RiskBench compares ids modulo 65536)
    by_modulo: dict[int, list[int]] = {}
    for m, actor_id in enumerate(slot_ids):
        by_modulo.setdefault(actor_id % ID_MODULO, []).append(m)
    return by_modulo


def _read_boxes(
    bbox_path: Path, root: Path, frames: list[int], slot_ids: list[int]
) -> tuple[np.ndarray, np.ndarray, set[int]]:
    """``bbox.json``'s boxes per frame and slot (matched by id, else by id modulo 65536), their
    visibility, and the box ids matching no slot. Shapes: [T, M, 4], [T, M]."""
    bbox_raw = _expect_dict(_read_json(bbox_path, root), str(bbox_path), "the file")
    bbox_by_frame = {_integer(k, str(bbox_path), "frame key"): v for k, v in bbox_raw.items()}
    exact = {actor_id: m for m, actor_id in enumerate(slot_ids)}
    by_modulo = _slots_by_modulo(slot_ids)
    T, M = len(frames), len(slot_ids)
    box = np.zeros((T, M, 4), dtype=np.float32)
    box_visible = np.zeros((T, M), dtype=bool)
    unmatched: set[int] = set()
    for t, frame in enumerate(frames):
        entry = bbox_by_frame.get(frame)
        if entry is None:
            continue  # no box at all in this frame
        where = f"{bbox_path} [frame {frame:08d}]"
        for id_str, values in _expect_dict(entry, where, "the frame's boxes").items():
            box_id = _integer(id_str, where, "box id")
            if not isinstance(values, list) or len(values) != 4:
                raise CorruptClipError(f"{where}: box of {id_str} must be [x1, y1, x2, y2], got {values!r}")
            x1, y1, x2, y2 = (_number(v, where, f"box of {id_str}") for v in values)
            if x2 < x1 or y2 < y1:
                raise CorruptClipError(f"{where}: box of {id_str} has x2 < x1 or y2 < y1: {values}")
            m = exact.get(box_id)
            if m is None:
                candidates = by_modulo.get(box_id % ID_MODULO, [])
                m = candidates[0] if len(candidates) == 1 else None
            if m is None:
                unmatched.add(box_id)
                continue
            box[t, m] = (x1, y1, x2, y2)
            box_visible[t, m] = True
    return box, box_visible, unmatched


def _match_risk_ids(gt_risk: list[int], slot_ids: list[int], gt_path: Path, where_scenario: str) -> list[int]:
    """``GT_risk``'s ids as the clip's actor ids: exact, else the one actor equal modulo 65536 (RiskBench's
    rule)."""
    exact, by_modulo = set(slot_ids), _slots_by_modulo(slot_ids)
    risk_actor_ids: list[int] = []
    for gt_id in gt_risk:
        if gt_id in exact:
            match = gt_id
        else:
            candidates = [slot_ids[m] for m in by_modulo.get(gt_id % ID_MODULO, [])]
            if len(candidates) > 1:
                raise CorruptClipError(
                    f"{where_scenario}: GT risk id {gt_id} ({gt_path}) matches several actors modulo "
                    f"{ID_MODULO}: {candidates}"
                )
            if not candidates:
                raise CorruptClipError(
                    f"{where_scenario}: GT risk actor {gt_id} ({gt_path}) is not among the scenario's actors "
                    f"(compared modulo {ID_MODULO})"
                )
            match = candidates[0]
        if match not in risk_actor_ids:
            risk_actor_ids.append(match)
    return risk_actor_ids


def _read_collision(scenario_dir: Path) -> tuple[int, object, object]:
    # collision_frame.json: (impact frame, the actor's id, its type)
    col_path = scenario_dir / "collision_frame.json"
    collision = _expect_dict(_read_json(col_path, scenario_dir), str(col_path), "the file")
    if "frame" not in collision:
        raise CorruptClipError(f"{col_path}: no 'frame'")
    return _integer(collision["frame"], str(col_path), "frame"), collision.get("id"), collision.get("type")
