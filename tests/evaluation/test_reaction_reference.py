"""The reaction reference on hand-built clips: the ego (along +x at 10 m/s) brakes or does not, an actor
crosses its path or stands beside it; the flags follow the labeller's rule on the logged ego."""

import json
import math

import numpy as np
import pytest
import torch

from tests.data.hand_clips import hand_clip, static
from tests.evaluation.rule_clips import closing, spying
from torchrl_riskworld import keys
from torchrl_riskworld.data.clip_format import ClipAnnotation, save_clip
from torchrl_riskworld.data.generate import write_metadata
from torchrl_riskworld.evaluation.baselines import main
from torchrl_riskworld.evaluation.clip_scoring import split_loader
from torchrl_riskworld.evaluation.reaction_reference import (
    ReactionReference,
    closing_onset,
    held_motion,
    logged_path,
    logged_reactions,
    manoeuvre_onset,
    manoeuvre_runs,
    reacted_to,
)

T = 60
DT = 0.05
REACTION = (30, 49)  # the ego brakes at 8 m/s² over these frames, from 10 to 2 m/s
CROSSING_FRAME = 50  # the crossing actor is on the path then, where the un-reacted ego would be
START_ROW = 22  # the crossing actor stands until this frame, then drives across at 10 m/s


def braking_clip(actors, *, reaction=REACTION, brakes=True):
    """``hand_clip`` with the ego at 10 m/s along +x that brakes at 8 m/s² over ``reaction`` (when
    ``brakes``)."""
    speed = torch.full((T,), 10.0)
    if brakes:
        first, last = reaction
        drop = torch.zeros(T)
        drop[first : last + 1] = 8.0 * DT
        speed = speed - drop.cumsum(0)
    x = torch.cat((torch.zeros(1), (speed[1:] * DT).cumsum(0)))
    clip = hand_clip(x.tolist(), actors)
    clip.set(keys.CLIP_EGO_SPEED, speed)
    return clip


def crossing(x=25.0, start=START_ROW, speed=10.0):
    """An actor standing at (x, y0) until frame ``start``, then moving along +y at ``speed``, on y = 0 at
    :data:`CROSSING_FRAME`.

    At x = 25 m the un-reacted ego (at 10 m/s from frame 29, at x = 14.5 m) meets it; the braking ego stays
    short of it."""
    y0 = -speed * DT * (CROSSING_FRAME - start)
    rows = torch.arange(T, dtype=torch.float32)
    y = y0 + speed * DT * (rows - start).clamp_min(0)
    velocity = torch.stack((torch.zeros(T), torch.where(rows >= start, speed, 0.0)), -1)
    return torch.stack((torch.full((T,), x), y), -1), velocity, torch.ones(T, dtype=torch.bool)


def test_logged_reactions_are_the_labellers_windows_against_the_unreacted_ego():
    assert logged_reactions(braking_clip([crossing()])) == [REACTION]
    assert logged_reactions(braking_clip([crossing()], brakes=False)) == []
    # A blip (speed down by 0.4 m/s, under half of material_speed) is no reaction.
    assert logged_reactions(braking_clip([crossing()], reaction=(30, 30))) == []


def test_an_actor_crossing_ahead_is_flagged_from_the_look_ahead_before_the_reaction_to_its_end():
    clip = braking_clip([crossing()])
    for lead in (0.0, 0.5, 1.0):
        flags = ReactionReference(lead=lead, opening="lead").flags(clip)
        opens = REACTION[0] - round(lead / DT)
        assert flags[:, 0].tolist() == [opens <= t <= REACTION[1] for t in range(T)], lead


def test_an_ego_that_never_reacts_flags_nothing():
    clip = braking_clip([crossing(x=60.0), static(20.0, 4.0, T)], brakes=False)
    for opening in ("lead", "actor_change"):
        assert not ReactionReference(lead=3.0, gap=10.0, opening=opening).flags(clip).any()


def test_of_two_actors_the_one_on_the_egos_path_is_the_one_reacted_to():
    clip = braking_clip([static(25.0, 4.0, T), crossing()])  # parked 2 m beside the path, and crossing it
    assert reacted_to(clip, REACTION[0], frames=40) == (1, 0.0)
    flags = ReactionReference(lead=1.0, gap=5.0, opening="lead").flags(clip)
    assert not flags[:, 0].any() and flags[:, 1].any()
    # Nothing within the gap: the reaction answers no actor (a slower car driving 2 m beside the path).
    far = braking_clip([closing(18.0, 5.0, T, y=4.0)])
    assert reacted_to(far, REACTION[0], frames=40)[1] == pytest.approx(2.0)
    assert not ReactionReference(lead=1.0, gap=1.0).flags(far).any()


def test_a_standing_car_beside_the_path_is_passed_not_answered_though_nearer_than_the_car_ahead():
    """A car waiting 2 m beside the ego's path (at a roundabout's other entry) comes nearer the un-reacted ego
    than the slower car ahead that the ego brakes for; only a standing car the un-reacted ego would touch is
    what it answers."""
    waiting, ahead = static(25.0, 4.0, T), closing(22.0, 7.0, T)
    slot, gap = reacted_to(braking_clip([waiting, ahead]), REACTION[0], frames=40)
    assert slot == 1 and 2.0 < gap < 10.0
    assert reacted_to(braking_clip([waiting]), REACTION[0], frames=40) == (-1, math.inf)
    # Standing over the attribution frames only: a car that stopped there is standing too.
    rows = torch.arange(T, dtype=torch.float32)
    x = 25.0 - 3.0 * DT * (20 - rows).clamp_min(0)  # at 3 m/s until it stops at frame 20
    velocity = torch.stack((torch.where(rows < 20, 3.0, 0.0), torch.zeros(T)), -1)
    stopped = (torch.stack((x, torch.full((T,), 4.0)), -1), velocity, waiting[2])
    assert reacted_to(braking_clip([stopped, ahead]), REACTION[0], frames=40)[0] == 1
    # In the path, where the un-reacted ego would run into it, a standing car is what the ego answers (the
    # car ahead of it on the other lane).
    beside = closing(22.0, 7.0, T, y=4.0)
    assert reacted_to(braking_clip([static(25.0, 0.0, T), beside]), REACTION[0], frames=40) == (0, 0.0)
    # Not reached within the attribution's frames, it is not.
    assert reacted_to(braking_clip([static(40.0, 0.0, T)]), REACTION[0], frames=20) == (-1, math.inf)


def test_an_actor_behind_the_ego_is_not_what_it_reacts_to():
    behind = closing(-8.0, 10.0, T, y=0.0)  # following at the ego's speed, 8 m back
    clip = braking_clip([behind])
    assert reacted_to(clip, REACTION[0], frames=40) == (-1, math.inf)


def test_the_window_opens_no_earlier_than_the_actors_manoeuvre_with_actor_change():
    clip = braking_clip([crossing()])
    assert manoeuvre_onset(clip, 0, REACTION[0], change=0.2, lag=3) == START_ROW
    early = ReactionReference(lead=2.0, opening="actor_change").flags(clip)[:, 0]
    assert early.tolist() == [START_ROW <= t <= REACTION[1] for t in range(T)]
    everything = ReactionReference(lead=2.0, opening="lead").flags(clip)[:, 0]  # 2 s before: the clip's start
    assert everything.tolist() == [t <= REACTION[1] for t in range(T)]
    # A parked car on the path never changes its acceleration: only L limits its window.
    parked = braking_clip([static(30.0, 0.0, T)])
    assert manoeuvre_onset(parked, 0, REACTION[0], change=0.2, lag=3) is None
    flags = ReactionReference(lead=0.5, opening="actor_change").flags(parked)[:, 0]
    assert flags.tolist() == [REACTION[0] - 10 <= t <= REACTION[1] for t in range(T)]


def slows_then_goes(x: float):
    """An actor crossing the ego's path along +y at 5 m/s that brakes at 2 m/s² from frame 5 (away from the
    ego: yielding), speeds up at 2 m/s² from frame 15 (towards it: the cue) and holds its speed from frame
    24 (settling); on y = 0 at :data:`CROSSING_FRAME`, like :func:`crossing`."""
    rows = torch.arange(T)
    acceleration = torch.where(
        rows >= 24, 0.0, torch.where(rows >= 15, 2.0, torch.where(rows >= 5, -2.0, 0.0))
    )
    speed = 5.0 + (acceleration * DT).cumsum(0)
    y = torch.cat((torch.zeros(1), (speed[1:] * DT).cumsum(0)))
    y = y - y[CROSSING_FRAME]
    velocity = torch.stack((torch.zeros(T), speed), -1)
    return torch.stack((torch.full((T,), x), y), -1), velocity, torch.ones(T, dtype=torch.bool)


def test_a_change_that_pauses_for_at_most_lag_frames_is_one_manoeuvre():
    """Speeding up in two steps (1 m/s² from frame 10, 2 m/s² from 16) is one manoeuvre: the change pauses
    3 frames, no longer than the lag it is measured over; the speed-up's end 6 frames later is another."""
    rows = torch.arange(T)
    acceleration = torch.where(
        rows >= 25, 0.0, torch.where(rows >= 16, 2.0, torch.where(rows >= 10, 1.0, 0.0))
    )
    speed = 5.0 + (acceleration * DT).cumsum(0)
    y = torch.cat((torch.zeros(1), (speed[1:] * DT).cumsum(0)))
    velocity = torch.stack((torch.zeros(T), speed), -1)
    clip = braking_clip(
        [
            (
                torch.stack((torch.full((T,), 28.0), y - y[CROSSING_FRAME]), -1),
                velocity,
                torch.ones(T, dtype=torch.bool),
            )
        ]
    )
    assert manoeuvre_runs(clip, 0, REACTION[0], change=0.2, lag=3)[1] == [(10, 18), (25, 27)]
    assert manoeuvre_runs(clip, 0, REACTION[0], change=0.2, lag=2)[1] == [(10, 11), (16, 17), (25, 26)]


def test_a_smooth_change_starts_where_the_acceleration_began_to_change_and_a_step_where_it_steps():
    """A minimum-jerk speed-up of 0.4 m/s over 20 frames from frame 10 first changes its acceleration by more
    than 0.2 m/s² over 3 frames at frame 14 (against frame 11); its acceleration was already changing on the
    2 frames before, so its run starts at 12. A step of acceleration at frame 10 starts at 10."""
    rows = torch.arange(T, dtype=torch.float32)
    x = ((rows - 10) / 20).clamp(0, 1)
    smooth = 5.0 + 0.4 * x**3 * (10 - 15 * x + 6 * x**2)
    stepped = 5.0 + 1.0 * DT * (rows - 9).clamp_min(0)  # 1 m/s² from frame 10
    for speed, start in ((smooth, 12), (stepped, 10)):
        y = torch.cat((torch.zeros(1), (speed[1:] * DT).cumsum(0)))
        actor = (
            torch.stack((torch.full((T,), 28.0), y - y[CROSSING_FRAME]), -1),
            torch.stack((torch.zeros(T), speed), -1),
            torch.ones(T, dtype=torch.bool),
        )
        assert manoeuvre_runs(braking_clip([actor]), 0, REACTION[0], change=0.2, lag=3)[1][0][0] == start


def test_a_run_never_starts_on_frames_whose_acceleration_was_not_measured():
    """A car steering towards the ego's path with its lateral acceleration growing by 0.15 m/s² a frame from
    frame 8, first logged at frame 10: frame 10's acceleration is against an unlogged frame, so its run starts
    at 12, where the change is measured, and stays a closing manoeuvre. One whose acceleration grows from the
    clip's first frame: its run starts at 2 (frame 0 has no measured acceleration)."""
    rows = torch.arange(T, dtype=torch.float32)
    for first_logged, growing_from, start in ((10, 8, 12), (0, 0, 2)):
        lateral_speed = (0.15 * (rows - growing_from).clamp_min(0) * DT).cumsum(0)
        present = rows >= first_logged
        xy = torch.stack((20.0 + 5.0 * DT * rows, -6.0 + (lateral_speed * DT).cumsum(0)), -1)
        velocity = torch.stack((torch.full((T,), 5.0), lateral_speed), -1)
        clip = braking_clip([(xy * present[:, None], velocity * present[:, None], present)])
        assert manoeuvre_runs(clip, 0, REACTION[0], change=0.2, lag=3)[1][0][0] == start, first_logged
        assert closing_onset(clip, 0, REACTION[0], change=0.2, lag=3) == start, first_logged


def test_the_path_is_the_egos_when_the_manoeuvre_began():
    """A slower car 2 m ahead of the ego and 4 m beside its path drifts towards the path (0.25 m/s² from frame
    3); when the ego reacts it has passed where the car was then, and the drift points little at the ego's
    position there (by 0.08 m/s², under 0.1); it points straight at the ego's path as it was at frame 3."""
    rows = torch.arange(T, dtype=torch.float32)
    lateral_speed = 0.25 * DT * (rows - 2).clamp_min(0)
    lateral = torch.cat((torch.zeros(1), (lateral_speed[1:] * DT).cumsum(0)))
    xy = torch.stack((3.5 + 5.0 * DT * (rows - 3), -4.0 + lateral), -1)  # 2 m ahead of the ego at frame 3
    velocity = torch.stack((torch.full((T,), 5.0), lateral_speed), -1)
    clip = braking_clip([(xy, velocity, torch.ones(T, dtype=torch.bool))])
    assert closing_onset(clip, 0, REACTION[0], change=0.2, lag=3) == 3


def test_the_window_opens_at_the_manoeuvre_that_turned_the_actor_towards_the_ego_with_closing_change():
    clip = braking_clip([slows_then_goes(x=28.0)])
    assert manoeuvre_runs(clip, 0, REACTION[0], change=0.2, lag=3)[1] == [(5, 7), (15, 17), (24, 26)]
    # The last manoeuvre is its settling; the one that turned it towards the ego is the speed-up.
    assert manoeuvre_onset(clip, 0, REACTION[0], change=0.2, lag=3) == 24
    assert closing_onset(clip, 0, REACTION[0], change=0.2, lag=3) == 15
    flags = ReactionReference(lead=2.0, gap=5.0, opening="closing_change").flags(clip)[:, 0]
    assert flags.tolist() == [15 <= t <= REACTION[1] for t in range(T)]
    # An actor that only ever slows (yields) was never turned towards the ego: only L limits its window.
    yielding = braking_clip([crossing()])
    yielding.get(keys.CLIP_ACTOR_VELOCITY)[:, 0, 1] *= -1  # it moves, and speeds up, away from the path
    assert closing_onset(yielding, 0, REACTION[0], change=0.2, lag=3) is None
    assert closing_onset(braking_clip([static(30.0, 0.0, T)]), 0, REACTION[0], change=0.2, lag=3) is None


def test_a_car_ahead_pulling_out_towards_the_egos_path_is_closing_though_it_moves_away():
    """A car 4 m off the ego's path ahead, rolling at 2 m/s angled 30° towards it, that speeds up at 2 m/s²
    from frame 12: its acceleration points away from the ego behind it, but straight at the ego's path, so
    the pull-out is the closing manoeuvre; an actor on the path gets no such allowance."""
    rows = torch.arange(T, dtype=torch.float32)
    speed = 2.0 + 2.0 * DT * (rows - 11).clamp_min(0)  # faster from frame 12
    heading = torch.tensor(np.radians(30.0), dtype=torch.float32)
    along = torch.stack((heading.cos(), heading.sin()))
    travelled = torch.cat((torch.zeros(1), (speed[1:] * DT).cumsum(0)))
    xy = torch.tensor([30.0, -4.0]) + travelled.unsqueeze(-1) * along
    clip = braking_clip([(xy, speed.unsqueeze(-1) * along, torch.ones(T, dtype=torch.bool))])
    assert closing_onset(clip, 0, REACTION[0], change=0.2, lag=3) == 12
    on_path = braking_clip(
        [(xy - torch.tensor([0.0, xy[12, 1]]), speed.unsqueeze(-1) * along, torch.ones(T, dtype=torch.bool))]
    )
    assert closing_onset(on_path, 0, REACTION[0], change=0.2, lag=3) is None


def test_a_turn_towards_the_egos_path_from_inside_its_lane_is_not_closing():
    """A car 50 m ahead driving along the ego's heading that turns towards the line along it at 1 m/s²
    from frame 12: from 4 m off (beside the ego's lane) the turn points at its path and closes; from 2 m
    off (in the ego's lane, within PATH_MARGIN, as a car on a roundabout's ring follows its curve) it does
    not."""
    rows = torch.arange(T, dtype=torch.float32)
    lateral_speed = 1.0 * DT * (rows - 11).clamp_min(0)  # towards the path (+y) from frame 12
    travelled = torch.stack(
        (5.0 * DT * rows, torch.cat((torch.zeros(1), (lateral_speed[1:] * DT).cumsum(0)))), -1
    )
    velocity = torch.stack((torch.full((T,), 5.0), lateral_speed), -1)
    present = torch.ones(T, dtype=torch.bool)
    for off, expected in ((4.0, 12), (2.0, None)):
        clip = braking_clip([(torch.tensor([50.0, -off]) + travelled, velocity, present)])
        assert closing_onset(clip, 0, REACTION[0], change=0.2, lag=3) == expected, off


def _on_ring(radius, arc):
    angle = arc / radius
    return torch.stack((radius * angle.sin(), radius * (1 - angle.cos())), -1), angle


def test_on_a_curve_the_unreacted_ego_follows_the_road_and_through_a_swerve_holds_its_motion():
    """An ego on a ring of radius 15 m brakes for a car stopped on the ring ahead, which the ring's tangent
    at the reaction passes more than 5 m off: the un-reacted ego reaches it along the logged path (even with
    a yaw rate that had not turned onto the ring yet), or holding its turn. An ego that brakes and swerves
    around a car parked in its lane still names it: the un-reacted ego holding its motion drives into it."""
    radius = 15.0
    clip = braking_clip([])
    ring, angle = _on_ring(radius, clip.get(keys.CLIP_EGO_XY)[:, 0])  # the straight clip's x: distance driven
    parked, _ = _on_ring(radius, torch.tensor(30.0))  # 30 m along the ring: the braking ego stops short of it
    curved = hand_clip(ring[:, 0].tolist(), [static(*parked.tolist(), T)], ego_y=ring[:, 1].tolist())
    curved.set(keys.CLIP_EGO_HEADING, angle)
    curved.set(keys.CLIP_EGO_SPEED, clip.get(keys.CLIP_EGO_SPEED))
    assert logged_reactions(curved) == [REACTION]
    base = REACTION[0] - 1
    tangent = torch.stack((angle[base].cos(), angle[base].sin()))
    offset = parked - ring[base]
    assert abs(float(offset[0] * tangent[1] - offset[1] * tangent[0])) > 5.0
    # Its yaw rate logged as 0 (still leaving a straight entry): the logged path reaches the car.
    assert reacted_to(curved, REACTION[0], frames=40) == (0, 0.0)
    assert ReactionReference(lead=1.0, gap=1.0, opening="lead").flags(curved)[:, 0].any()
    moved, heading = logged_path(curved, base, torch.tensor([base, base + 10]))
    later, later_angle = _on_ring(radius, clip.get(keys.CLIP_EGO_XY)[base, 0] + 5.0)  # 0.5 s on at 10 m/s
    assert torch.allclose(moved[0], ring[base]) and torch.allclose(moved[1], later, atol=0.05)
    # Holding its turn (yaw rate speed / radius), the un-reacted ego stays on the ring too.
    curved.set(keys.CLIP_EGO_YAW_RATE, clip.get(keys.CLIP_EGO_SPEED) / radius)
    moved, heading = held_motion(curved, base, torch.tensor([base, base + 10]))
    assert torch.allclose(moved[1], later, atol=1e-3) and heading[1] == pytest.approx(float(later_angle))
    # A swerve: the braking ego steers 3 m left past a car parked on its straight path.
    swerve = braking_clip([static(25.0, 0.0, T)])
    rows = torch.arange(T, dtype=torch.float32)
    y = 3.0 * ((rows - REACTION[0]) / 10).clamp(0.0, 1.0)
    swerve.set(keys.CLIP_EGO_XY, torch.stack((swerve.get(keys.CLIP_EGO_XY)[:, 0], y), -1))
    assert reacted_to(swerve, REACTION[0], frames=40) == (0, 0.0)


def test_an_actor_the_ego_runs_into_is_flagged_on_every_frame():
    clip = braking_clip([static(30.0, 0.0, T)], brakes=False)  # the ego's front reaches it at frame 52
    assert not logged_reactions(clip)
    assert ReactionReference(lead=0.0).flags(clip)[:, 0].all()


def _annotation(name, split, scenario_type, window):
    return ClipAnnotation(
        name=name,
        scenario_type=scenario_type,
        risk_actor_ids=[0] if window else [],
        event_interval=window,
        behavior_window=window,
        critical_frame=window[1] if window else None,
        road_family="highway",
        layout_id=f"hand-{split}",
        split=split,
    )


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """Val: windows opening 0.5 s before the reaction; test: 1 s before. Frame numbers start at 1."""
    root = tmp_path_factory.mktemp("reaction")
    for split, lead in (("train", 0.5), ("val", 0.5), ("test", 1.0)):
        opened = [REACTION[0] - round(lead / DT) + 1, REACTION[1] + 1]
        for scenario_type, clip, window in (
            ("interactive", braking_clip([crossing()]), opened),
            ("non-interactive", braking_clip([crossing(x=60.0)], brakes=False), None),
        ):
            name = f"reaction-{split}-{scenario_type}_00000_s0_clear_"
            save_clip(
                root / "clips" / scenario_type / name, clip, _annotation(name, split, scenario_type, window)
            )
    write_metadata(root)
    return root


def test_the_reference_is_fitted_on_val_never_on_test(dataset):
    load, read = spying(dataset)
    grids = dict(leads=(0.0, 0.5, 1.0), gaps=(1.0, 5.0), attributions=(2.0,), openings=("lead",))
    reference = ReactionReference.fit(load, dataset, **grids)
    assert set(read) == {"val"}
    assert reference.lead == 0.5 and reference.gap == 1.0 and reference.opening == "lead"
    chosen = reference.parameters
    assert chosen["chosen_on"] == "val" and chosen["lead_s"] == 0.5
    assert chosen["val_all_f1"] == pytest.approx(1.0, abs=1e-4)
    assert ReactionReference.fit(split_loader(dataset), dataset, val_split="test", **grids).lead == 1.0
    assert "reads the logged future" in reference.name


def test_the_fit_chooses_the_manoeuvre_threshold_for_the_openings_that_read_manoeuvres(dataset):
    load, read = spying(dataset)
    grids = dict(leads=(0.0, 0.5, 1.0), gaps=(1.0, 5.0), attributions=(2.0,))
    reference = ReactionReference.fit(
        load, dataset, openings=("closing_change",), changes=(0.1, 0.2), **grids
    )
    assert set(read) == {"val"} and reference.opening == "closing_change"
    assert reference.change in (0.1, 0.2) and reference.parameters["change_mps2"] == reference.change
    assert reference.parameters["changes"] == [0.1, 0.2]
    lead = ReactionReference.fit(split_loader(dataset), dataset, openings=("lead",), **grids)
    assert lead.parameters["change_mps2"] is None  # the lead opening reads no manoeuvre
    with pytest.raises(ValueError, match="at least one value"):
        ReactionReference.fit(split_loader(dataset), dataset, changes=(), **grids)


def test_fit_refuses_clips_of_another_split(dataset):
    clips = split_loader(dataset)
    with pytest.raises(ValueError, match="chosen on 'val' only"):
        ReactionReference.fit(lambda split: clips("test"), dataset)


def test_the_baselines_command_fits_and_scores_the_row(dataset, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["--data", str(dataset), "--methods", "reaction_future", "--out", str(out)]) == 0
    assert "| Reaction reference (reads the logged future) |" in capsys.readouterr().out
    row = json.loads((out / "metrics.json").read_text())["splits"]["test"][
        "Reaction reference (reads the logged future)"
    ]
    assert row["parameters"]["chosen_on"] == "val" and row["perception"] == "camera"
    # Val's L = 0.5 s on test, whose window opens 1 s before the reaction: 10 of its 40 frames missed.
    assert (row["all"]["TP"], row["all"]["FP"], row["all"]["FN"]) == (30, 0, 10)
