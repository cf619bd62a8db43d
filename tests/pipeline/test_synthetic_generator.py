"""tests.synthetic.generator: determinism, the known force law, anomalies and their labels."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.schema import FORCE_NAMES, TORQUE_NAMES, VELOCITY_NAMES
from tests.synthetic.generator import (
    ANOMALY_KINDS,
    FORCE_NOISE_STD,
    TORQUE_NOISE_STD,
    Anomaly,
    SyntheticError,
    make_episode,
    true_force,
    true_torque,
)


def test_deterministic_per_seed():
    a = make_episode(5, 6.0, anomalies=("force_step", "drift"))
    b = make_episode(5, 6.0, anomalies=("force_step", "drift"))
    c = make_episode(6, 6.0, anomalies=("force_step", "drift"))
    np.testing.assert_array_equal(a.t_ns, b.t_ns)
    assert a.columns.keys() == b.columns.keys()
    for name in a.columns:
        np.testing.assert_array_equal(a.columns[name], b.columns[name])
    assert a.events == b.events and a.metadata == b.metadata
    assert not np.array_equal(a.columns["force.z"], c.columns["force.z"])
    assert not np.array_equal(a.columns["lin_vel.x"], c.columns["lin_vel.x"])
    assert a.events != c.events


def test_schema_stamps_and_smooth_velocity():
    ep = make_episode(2, 5.0, rate_hz=500.0)
    ep.validate()
    assert len(ep) == 2500
    assert ep.t_ns.dtype == np.int64
    assert set(np.diff(ep.t_ns).tolist()) == {2_000_000}
    vel = ep.stack(VELOCITY_NAMES)
    assert (vel.std(axis=0) > 1e-3).all()  # every input varies (normalisation needs std > 0)
    assert np.abs(np.diff(vel, axis=0)).max() < 2e-3  # smooth at 500 Hz
    assert 0.02 < np.abs(vel[:, :2]).max() < 0.5  # wiping speeds, m/s


def test_true_force_holds_within_noise():
    ep = make_episode(11, 20.0)
    vel = ep.stack(VELOCITY_NAMES)
    res = ep.stack(FORCE_NAMES) - true_force(vel)
    n = res.shape[0]
    assert np.abs(res.mean(axis=0)).max() < 5 * FORCE_NOISE_STD / np.sqrt(n)
    np.testing.assert_allclose(res.std(axis=0), FORCE_NOISE_STD, rtol=0.05)
    tres = ep.stack(TORQUE_NAMES) - true_torque(true_force(vel), vel)
    np.testing.assert_allclose(tres.std(axis=0), TORQUE_NOISE_STD, rtol=0.05)
    # the law is not trivial: friction follows the sliding direction
    f = true_force(vel)
    assert np.corrcoef(f[:, 0], -vel[:, 0])[0, 1] > 0.7
    assert f[:, 2].std() > 0.1


@pytest.mark.parametrize("kind", ANOMALY_KINDS)
def test_anomaly_labels_and_effect(kind: str):
    anomaly = Anomaly(kind, start_s=1.5, duration_s=0.3, magnitude=6.0)
    ep = make_episode(3, 4.0, anomalies=[anomaly])
    (event,) = ep.events
    assert event.kind == kind
    assert event.start_ns == int(ep.t_ns[1500]) and event.end_ns == int(ep.t_ns[1800])
    labels = ep.labels()
    assert labels.sum() == 300 and labels[1500:1800].all()
    assert ep.event_names()[1500] == kind and ep.event_names()[1499] == ""
    dev = ep.stack(FORCE_NAMES) - true_force(ep.stack(VELOCITY_NAMES))
    inside, outside = dev[1500:1800], np.concatenate([dev[:1500], dev[1800:]])
    assert np.abs(outside).max() < 6 * FORCE_NOISE_STD
    clean = true_force(ep.stack(VELOCITY_NAMES))[1500:1800]
    if kind == "force_step":
        assert inside[:, 2].mean() == pytest.approx(6.0, abs=0.1)
    elif kind == "spike":
        assert inside[:, 2].min() > 6.0 - 6 * FORCE_NOISE_STD
    elif kind == "drift":
        ramp = 6.0 * np.arange(300) / 300
        assert np.abs(inside[:, 2] - ramp).max() < 6 * FORCE_NOISE_STD
    else:
        forced = clean + inside
        assert np.abs(forced).max() < 6 * FORCE_NOISE_STD  # force is noise only


def test_default_anomalies_placed_apart_and_labelled():
    ep = make_episode(9, 20.0, anomalies=ANOMALY_KINDS)
    assert [e.kind for e in ep.events] == list(ANOMALY_KINDS)
    ends = [e.end_ns for e in ep.events]
    starts = [e.start_ns for e in ep.events]
    assert all(e < s for e, s in zip(ends[:-1], starts[1:], strict=True))
    assert ep.t_ns[0] + 10**9 <= starts[0] and ends[-1] <= ep.t_ns[-1] - 10**9 + 1
    expected = sum(round((e.end_ns - e.start_ns) / 1e6) for e in ep.events)
    assert ep.labels().sum() == expected
    assert ep.metadata["anomalies"] == [e.to_json() for e in ep.events]


def test_pose_is_integrated_from_velocity():
    ep = make_episode(4, 2.0)
    q = ep.stack(("quat.w", "quat.x", "quat.y", "quat.z"))
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    pos = ep.stack(("pos.x", "pos.y", "pos.z"))
    # the tool starts pointing down (180 deg about world x): world v = (vx, -vy, -vz)
    v0 = ep.stack(VELOCITY_NAMES)[0, :3]
    np.testing.assert_allclose((pos[1] - pos[0]) * 1000.0, v0 * [1, -1, -1], atol=1e-12)
    speed_world = np.linalg.norm(np.diff(pos, axis=0), axis=1) * 1000.0
    speed_tool = np.linalg.norm(ep.stack(VELOCITY_NAMES)[:-1, :3], axis=1)
    np.testing.assert_allclose(speed_world, speed_tool, rtol=1e-9)


def test_continuation_chunks_join():
    whole = make_episode(8, 2.0)
    second = make_episode(8, 1.0, start_ns=int(whole.t_ns[1000]), t0_s=1.0)
    np.testing.assert_array_equal(second.t_ns, whole.t_ns[1000:])
    np.testing.assert_allclose(second.stack(VELOCITY_NAMES), whole.stack(VELOCITY_NAMES)[1000:])


def test_bad_settings_raise():
    with pytest.raises(SyntheticError, match="unknown anomaly kind 'quake'"):
        make_episode(0, 5.0, anomalies=("quake",))
    with pytest.raises(SyntheticError, match="too short for 2 anomalies"):
        make_episode(0, 3.0, anomalies=("force_step", "drift"))
    with pytest.raises(SyntheticError, match="lies outside"):
        make_episode(0, 2.0, anomalies=[Anomaly("spike", 5.0)])
