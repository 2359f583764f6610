"""Beyond the thesis (issue 15): 3D formations, named shapes, shape schedules and their slot assignment
(quadlib.formation.shapes, quadlib.formation.schedule, the 3D / time-varying paths of quadlib.formation.geometry
and quadlib.formation.references)."""
import itertools
from dataclasses import replace

import numpy as np
import pytest

from quadlib.formation.geometry import (
    E,
    N_ERRORS_3D,
    FormationGeometry,
    V,
    body_to_earth,
    desired_position,
    error_model,
    error_model_B_inverse,
    formation_error,
    formation_velocity,
    leader_velocity,
    lyapunov,
    relative_position,
)
from quadlib.formation.references import follower_reference_horizon, pd_follower_reference
from quadlib.formation.schedule import ShapePhase, ShapeSchedule, smootherstep
from quadlib.formation.shapes import (
    SHAPES,
    FormationShape,
    closest_distance,
    cone,
    diamond,
    line_abreast,
    line_in_trail,
    make_shape,
    ring,
    v_shape,
    vertical_column,
)
from quadlib.vehicle.model import N_STATES, State

K4 = np.array([1.0, 2.0, 0.5, 1.5])


# --- smooth random 3D trajectories (analytic derivatives) -------------------------------------------------

def _smooth(rng, n_terms=3):
    """Random sum of sinusoids s(t) and its derivative."""
    a, w, ph = rng.uniform(-1, 1, n_terms), rng.uniform(0.2, 1.5, n_terms), rng.uniform(0, 2 * np.pi, n_terms)
    return (lambda t: np.sum(a * np.sin(np.multiply.outer(t, w) + ph), axis=-1),
            lambda t: np.sum(a * w * np.cos(np.multiply.outer(t, w) + ph), axis=-1))


def _states(t, x, y, z, psi):
    """12-states (len(t), 12) with position, velocity, heading and r = psi' (phi = theta = 0)."""
    out = np.zeros(np.shape(t) + (N_STATES,))
    for (pos, vel), sig in (((State.X, State.XDOT), x), ((State.Y, State.YDOT), y), ((State.Z, State.ZDOT), z),
                            ((State.PSI, State.R), psi)):
        out[..., pos], out[..., vel] = sig[0](t), sig[1](t)
    return out


def _trajectory(rng):
    sig = [_smooth(rng) for _ in range(4)]
    return lambda t: _states(np.asarray(t, float), *sig)


def _body_velocity_3d(x):
    """A vehicle's own [v_x, v_y, psi', zdot] (5.4)-(5.5) from its state."""
    v, psidot = leader_velocity(x, 3)
    return np.concatenate([v[..., :2], psidot[..., None], v[..., 2:]], axis=-1)


def _schedule(**kw):
    """V -> line abreast -> cone (3D) for 4 followers, 2 s transitions."""
    phases = ((0.0, v_shape(4, 2.0)), (1.0, line_abreast(4, 2.0)), (4.0, cone(4, 2.0)))
    return ShapeSchedule(phases, **{"transition": 2.0, "min_separation": 1.0, **kw})


# --- 3D kinematics ------------------------------------------------------------------------------------------

def test_z_offsets_are_rotated_by_the_leader_yaw_only(rng):
    xl = rng.normal(size=(50, N_STATES))
    xl[:, State.PHI], xl[:, State.THETA] = rng.uniform(-1, 1, (2, 50))       # a tilted leader
    lam = rng.uniform(-3, 3, (50, 3))
    p = desired_position(xl, lam)                                              # (5.64) in 3D
    c, s = np.cos(xl[:, State.PSI]), np.sin(xl[:, State.PSI])
    np.testing.assert_allclose(p[:, 0], xl[:, State.X] + c * lam[:, 0] - s * lam[:, 1], atol=1e-12)
    np.testing.assert_allclose(p[:, 1], xl[:, State.Y] + s * lam[:, 0] + c * lam[:, 1], atol=1e-12)
    np.testing.assert_array_equal(p[:, 2], xl[:, State.Z] + lam[:, 2])        # z: not rotated at all
    level = xl.copy()
    level[:, [State.PHI, State.THETA]] = 0.0
    np.testing.assert_array_equal(desired_position(level, lam), p)             # roll/pitch do not tilt it
    xf = rng.normal(size=(50, N_STATES))
    xf[:, [State.X, State.Y, State.Z]] = p
    np.testing.assert_allclose(relative_position(xl, xf, dim=3), lam, atol=1e-12)   # (5.6)-(5.7) + z round trip
    np.testing.assert_allclose(formation_error(xl, xf, lam, xf[:, State.PSI] - xl[:, State.PSI]), 0.0, atol=1e-12)
    np.testing.assert_array_equal(desired_position(xl, lam[:, :2]), p[:, :2])  # planar = first two coordinates


def test_planar_is_the_first_three_channels_of_3d_bit_for_bit(rng):
    """A 3D offset with z = 0 gives exactly the planar (5.14)-(5.25) in its first three channels."""
    xl, xf = rng.normal(size=(2, 40, N_STATES)) * [[1.0] * 7 + [0.3] + [1.0] * 4]
    lam2, rate2 = rng.uniform(-3, 3, (40, 2)), rng.normal(size=(40, 2))
    lam3, rate3 = np.c_[lam2, np.zeros(40)], np.c_[rate2, rng.normal(size=40)]
    yaw, K = rng.uniform(-1, 1, 40), np.array([1.0, 0.7, 2.0])
    e2, e3 = formation_error(xl, xf, lam2, yaw), formation_error(xl, xf, lam3, yaw)
    assert e2.shape == (40, 3) and e3.shape == (40, 4)
    np.testing.assert_array_equal(e3[:, :3], e2)
    np.testing.assert_array_equal(e3[:, E.EZ], xl[:, State.Z] - xf[:, State.Z])     # e_z = 0 - (z_i - z_L)
    (v2, w), (v3, _) = leader_velocity(xl, 2), leader_velocity(xl, 3)
    a2, b2 = error_model(e2, lam2, v2, w, yaw, rate2)
    a3, b3 = error_model(e3, lam3, v3, w, yaw, rate3)
    np.testing.assert_array_equal(a3[:, :3], a2)
    np.testing.assert_array_equal(b3[:, :3, :3], b2)
    np.testing.assert_array_equal(b3[:, 3], np.broadcast_to([0, 0, 0, -1.0], (40, 4)))
    np.testing.assert_array_equal(formation_velocity(e3, lam3, v3, w, np.r_[K, 3.0], yaw, rate3)[:, :3],
                                  formation_velocity(e2, lam2, v2, w, K, yaw, rate2))
    for x in (xl, xf):   # the reference horizon: identical except the vertical channel's zdot
        h2 = follower_reference_horizon(xl[:21], x[0], lam2[0], 0.05, K, 0.2)
        h3 = follower_reference_horizon(xl[:21], x[0], lam3[0], 0.05, np.r_[K, 3.0], 0.2)
        np.testing.assert_array_equal(h3.errors[:, :3], h2.errors)
        np.testing.assert_array_equal(h3.v_body[:, :3], h2.v_body)
        others = [i for i in range(N_STATES) if i != State.ZDOT]
        np.testing.assert_array_equal(h3.states[:, others], h2.states[:, others])
        e_z = h3.errors[:, E.EZ]
        np.testing.assert_allclose(h3.states[:, State.ZDOT], h2.states[:, State.ZDOT] + 3.0 * e_z, atol=1e-12)
    # the PD follower command: the altitude reference is unchanged, v_ref gains the vertical channel
    (pv2, z2, zd2, _), (pv3, z3, zd3, pe3) = (pd_follower_reference(xl, xf, lam2, K),
                                               pd_follower_reference(xl, xf, lam3, np.r_[K, 3.0]))
    np.testing.assert_array_equal(pv3[:, :3], pv2)
    np.testing.assert_array_equal(z3, z2)
    np.testing.assert_array_equal(zd3, zd2)
    np.testing.assert_allclose(pv3[:, V.VZ], zd2 + 3.0 * pe3[:, E.EZ], atol=1e-12)


def test_B_inverse_3d(rng):
    e, yaw = rng.normal(size=(30, 4)), rng.uniform(-1, 1, 30)
    _, B = error_model(e, rng.normal(size=(30, 3)), rng.normal(size=(30, 3)), rng.normal(size=30), yaw)
    np.testing.assert_allclose(B @ error_model_B_inverse(e, yaw), np.broadcast_to(np.eye(4), (30, 4, 4)), atol=1e-14)


@pytest.mark.parametrize("yaw_offset", [0.0, 0.4])
def test_3d_time_varying_error_model_matches_finite_difference(rng, yaw_offset):
    """de/dt = A(e, lambda^d, d lambda^d/dt) + B(e) v_i against a central difference of e(t) built from the
    kinematics alone, with lambda^d(t) from a schedule in the middle of its transitions."""
    leader, follower = _trajectory(rng), _trajectory(rng)
    sched = _schedule()
    t = np.linspace(0.5, 6.5, 241)
    h = 1e-5

    def err(tt):
        return formation_error(leader(tt)[:, None], follower(tt)[:, None], sched.offsets(tt), yaw_offset)

    e_dot_fd = (err(t + h) - err(t - h)) / (2 * h)
    offsets, rates, _ = sched.evaluate(t)
    v_l, w = leader_velocity(leader(t)[:, None], 3)
    a, b = error_model(err(t), offsets, v_l, w, yaw_offset, rates)
    e_dot = a + np.einsum("...ij,...j->...i", b, _body_velocity_3d(follower(t))[:, None])
    assert np.max(np.abs(rates)) > 0.5                     # the offsets really move
    np.testing.assert_allclose(e_dot, e_dot_fd, atol=1e-6)
    a_constant, _ = error_model(err(t), offsets, v_l, w, yaw_offset)   # without the feed-forward it is wrong
    assert np.max(np.abs(a_constant - a)) > 0.5


def test_lyapunov_decreases_through_3d_shape_changes(rng):
    """Follower kinematics driven by (5.25) with the vertical channel and the offset-rate feed-forward behind a
    moving, turning, climbing leader while the schedule changes shape: e = e0 exp(-K t) exactly, so V = e'e/2
    decreases; without the feed-forward the error is pushed away during the transitions."""
    leader, sched, yaw_offset = _trajectory(rng), _schedule(), 0.3
    i = 2                                                   # follower 2 moves in every transition

    def rhs(t, s, feed_forward=True):                      # s = [x, y, z, psi]
        xl, xf = leader(np.array(t)), np.zeros(N_STATES)
        xf[[State.X, State.Y, State.Z, State.PSI]] = s
        off, rate, _ = sched.evaluate(t)
        v_ref, _, _, _ = pd_follower_reference(xl, xf, off[i], K4, yaw_offset, rate[i] if feed_forward else None)
        return np.array([*body_to_earth(v_ref[V.VX], v_ref[V.VY], s[3]), v_ref[V.VZ], v_ref[V.PSIDOT]])

    def simulate(feed_forward):
        dt, s, t, errors = 2e-3, np.array([1.0, -1.0, 0.5, -0.5]), 0.0, []
        for _ in range(3500):
            xf = np.zeros(N_STATES)
            xf[[State.X, State.Y, State.Z, State.PSI]] = s
            errors.append(formation_error(leader(np.array(t)), xf, sched.offsets(t)[i], yaw_offset))
            f = lambda tt, ss: rhs(tt, ss, feed_forward)                                     # noqa: E731
            k1 = f(t, s); k2 = f(t + dt / 2, s + dt / 2 * k1); k3 = f(t + dt / 2, s + dt / 2 * k2)
            k4 = f(t + dt, s + dt * k3)
            s, t = s + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4), t + dt
        return dt * np.arange(len(errors)), np.array(errors)

    tt, errors = simulate(True)
    assert errors.shape == (3500, N_ERRORS_3D) and abs(errors[0, E.EZ]) > 0.1
    assert np.all(np.diff(lyapunov(errors)) < 0.0)
    np.testing.assert_allclose(errors, errors[0] * np.exp(-np.outer(tt, K4)), atol=1e-8)
    _, no_ff = simulate(False)
    assert np.max(np.abs(no_ff - errors[0] * np.exp(-np.outer(tt, K4)))) > 0.3


# --- prediction-based references in 3D ---------------------------------------------------------------------

def test_3d_reference_horizon_along_a_schedule_is_a_rigid_motion(rng):
    """e(k) = 0 and offsets taken at t + jT through a transition: the rolled error stays 0, z = z_L + lambda_z^d,
    and the velocity references (5.63) (with the feed-forward) are the derivative of the position references
    (5.64) in x, y AND z."""
    leader, sched = _trajectory(rng), _schedule()
    dt, N, t0, i = 0.02, 150, 3.5, 3
    t = t0 + dt * np.arange(N + 1)
    pred = leader(t)
    off, rate, _ = sched.evaluate(t)
    xf = np.zeros(N_STATES)
    xf[[State.X, State.Y, State.Z]] = desired_position(pred[0], off[0, i])
    xf[State.PSI] = pred[0, State.PSI] + 0.2
    h = follower_reference_horizon(pred, xf, off[:, i], dt, K4, 0.2, rate[:, i])
    np.testing.assert_allclose(h.errors, 0.0, atol=1e-12)
    ref = h.states
    np.testing.assert_allclose(ref[:, State.Z], pred[:, State.Z] + off[:, i, 2], atol=1e-12)
    pos = ref[:, [State.X, State.Y, State.Z]]
    vel_fd = (pos[2:] - pos[:-2]) / (2 * dt)
    assert np.ptp(off[:, i], axis=0).max() > 1.0           # the horizon spans a shape change
    np.testing.assert_allclose(ref[1:-1, [State.XDOT, State.YDOT, State.ZDOT]], vel_fd, atol=5e-3)
    # constant offsets over the same horizon: the position references no longer follow the schedule
    h_const = follower_reference_horizon(pred, xf, off[0, i], dt, K4, 0.2)
    assert np.max(np.abs(h_const.states[:, State.Z] - ref[:, State.Z])) > 0.5


def test_3d_reference_horizon_closed_form_equals_iterating_5_62(rng):
    leader, sched = _trajectory(rng), _schedule()
    dt, n1, i = 0.05, 41, 1
    t = 0.5 + dt * np.arange(n1)
    pred = leader(t)
    off, rate, _ = sched.evaluate(t)
    xf = pred[0] + rng.normal(size=N_STATES) * 0.5
    h = follower_reference_horizon(pred, xf, off[:, i], dt, K4, -0.1, rate[:, i])
    v_l, w = leader_velocity(pred, 3)
    e = formation_error(pred[0], xf, off[0, i], -0.1)
    assert np.abs(e).min() > 1e-3
    for j in range(n1):
        v = formation_velocity(e, off[j, i], v_l[j], w[j], K4, -0.1, rate[j, i])
        np.testing.assert_allclose(h.errors[j], e, atol=1e-12)
        np.testing.assert_allclose(h.v_body[j], v, atol=1e-12)
        a, b = error_model(e, off[j, i], v_l[j], w[j], -0.1, rate[j, i])
        e = e + dt * (a + b @ v)                                                  # (5.62) literally


# --- named shapes --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", sorted(SHAPES))
def test_every_shape_keeps_exactly_its_spacing(name):
    for n in range(1, 31):
        shape = make_shape(name, n, 1.7)
        assert shape.name == name and shape.offsets_array.shape == (n, 3)
        assert closest_distance(shape.offsets) == pytest.approx(1.7, rel=1e-9), (name, n)
        assert len(set(shape.offsets)) == n
        planar = name not in ("column", "cone")
        assert np.all(shape.offsets_array[:, 2] == 0.0) == planar


def test_shapes_look_like_their_names():
    np.testing.assert_allclose(v_shape(2).offsets_array, [[-2, -2, 0], [-2, 2, 0]], atol=1e-15)   # the thesis V
    np.testing.assert_allclose(v_shape(5, 1.0, np.pi / 3).offsets_array[[0, 4]],
                               [[-0.5, -np.sqrt(0.75), 0], [-1.5, -3 * np.sqrt(0.75), 0]], atol=1e-12)
    np.testing.assert_allclose(line_abreast(3, 2.0).offsets_array, [[0, -2, 0], [0, 2, 0], [0, -4, 0]])
    np.testing.assert_allclose(line_in_trail(3, 2.0).offsets_array, [[-2, 0, 0], [-4, 0, 0], [-6, 0, 0]])
    h = np.sqrt(2.0)
    np.testing.assert_allclose(diamond(3, 2.0).offsets_array, [[-h, -h, 0], [-h, h, 0], [-2 * h, 0, 0]], atol=1e-12)
    d8 = diamond(8, 1.0).offsets_array                       # the full 3x3 diamond: 3 followers per row
    assert sorted(np.round(-d8[:, 0] * np.sqrt(2)).astype(int).tolist()) == [1, 1, 2, 2, 2, 3, 3, 4]
    r = ring(12, 1.0).offsets_array
    np.testing.assert_allclose(np.linalg.norm(r, axis=1), 1.0 / (2 * np.sin(np.pi / 12)))
    np.testing.assert_allclose(r.mean(axis=0), 0.0, atol=1e-12)                 # centred on the leader
    np.testing.assert_allclose(ring(1, 3.0).offsets_array, [[-3, 0, 0]], atol=1e-15)
    np.testing.assert_allclose(vertical_column(2, 1.5).offsets_array, [[0, 0, 1.5], [0, 0, 3.0]])
    c = cone(9, 1.0, np.pi / 6).offsets_array              # ring 1: 2 slots at r = 0.5, ring 2: 6 at r = 1
    np.testing.assert_allclose(np.hypot(c[:, 1], c[:, 2]), [0.5] * 2 + [1.0] * 6 + [1.5], atol=1e-12)
    np.testing.assert_allclose(-c[:, 0], [np.cos(np.pi / 6)] * 2 + [2 * np.cos(np.pi / 6)] * 6
                               + [3 * np.cos(np.pi / 6)], atol=1e-12)


@pytest.mark.parametrize("call, match", [
    (lambda: v_shape(0), r"v_shape: n_followers must be an integer >= 1, got 0"),
    (lambda: ring(2.5), r"ring: n_followers must be an integer >= 1, got 2.5"),
    (lambda: diamond(True), r"diamond: n_followers must be an integer"),
    (lambda: line_abreast(3, -1.0), r"line_abreast: spacing must be > 0, got -1.0"),
    (lambda: cone(3, np.nan), r"cone: spacing must be finite"),
    (lambda: v_shape(3, 1.0, 0.2), r"v_shape: half_angle must lie in \[0.523599, 1.5708\] rad, got 0.2"),
    (lambda: make_shape("star", 3, 1.0), r"shape name must be one of \['circle', .*got 'star'"),
    (lambda: FormationShape("", ((1, 0),)), r"FormationShape.name must be a non-empty string"),
    (lambda: FormationShape("x", ((1, 0, 0, 0),)), r"FormationShape\('x'\).offsets must have shape"),
])
def test_shapes_reject_bad_input(call, match):
    with pytest.raises(ValueError, match=match):
        call()


# --- the schedule ---------------------------------------------------------------------------------------------

def test_smootherstep_is_c2_at_both_ends():
    s, ds, dds = smootherstep(np.array([-1.0, 0.0, 1.0, 2.0]))
    np.testing.assert_array_equal(s, [0, 0, 1, 1])
    np.testing.assert_array_equal(ds, 0.0)
    np.testing.assert_array_equal(dds, 0.0)
    tau, h = np.linspace(0.01, 0.99, 99), 1e-6
    np.testing.assert_allclose(ds, 0.0)
    np.testing.assert_allclose(smootherstep(tau)[1], (smootherstep(tau + h)[0] - smootherstep(tau - h)[0]) / (2 * h),
                               atol=1e-8)
    np.testing.assert_allclose(smootherstep(tau)[2], (smootherstep(tau + h)[1] - smootherstep(tau - h)[1]) / (2 * h),
                               atol=1e-7)


def test_schedule_transitions_are_continuous_and_end_on_the_shapes():
    sched = _schedule()
    starts = [p.start for p in sched.phases]
    ends = [p.start + p.transition for p in sched.phases]
    assert starts == [0.0, 1.0, 4.0] and ends == [0.0, 3.0, 6.0] and sched.t_settled == 6.0
    # endpoints: the previous shape at the start of a transition, the new shape (in assigned order) at its end
    for k in (1, 2):
        off, rate, acc = sched.evaluate(np.array([starts[k], ends[k]]))
        np.testing.assert_array_equal(off[0], sched.phase_offsets[k - 1])
        np.testing.assert_array_equal(off[1], sched.phase_offsets[k])
        np.testing.assert_array_equal(rate, 0.0)
        np.testing.assert_array_equal(acc, 0.0)
        assert sorted(map(tuple, off[1])) == sorted(sched.phases[k].shape.offsets)   # a permutation of its slots
    # holding phases: constant offsets, zero derivatives (before the schedule too)
    off, rate, acc = sched.evaluate(np.array([-5.0, 0.5, 3.5, 100.0]))
    np.testing.assert_array_equal(off[:2], sched.phase_offsets[[0, 0]])
    np.testing.assert_array_equal(off[2:], sched.phase_offsets[[1, 2]])
    assert not np.any(rate) and not np.any(acc)
    # C2 at every knot: values and both derivatives on either side agree
    for knot in starts[1:] + ends[1:]:
        eps = 1e-7
        left, right = sched.evaluate(knot - eps), sched.evaluate(knot + eps)
        for a, b in zip(left, right):
            np.testing.assert_allclose(a, b, atol=1e-5)
    # the derivatives are the derivatives (central differences), vectorised over any array of t
    t, h = np.linspace(-0.5, 7.0, 600).reshape(20, 30), 1e-6
    off, rate, acc = sched.evaluate(t)
    assert off.shape == rate.shape == acc.shape == (20, 30, 4, 3)
    np.testing.assert_allclose(rate, (sched.offsets(t + h) - sched.offsets(t - h)) / (2 * h), atol=1e-6)
    np.testing.assert_allclose(acc, (sched.evaluate(t + h)[1] - sched.evaluate(t - h)[1]) / (2 * h), atol=1e-5)
    # peak rate of a smootherstep blend: 15/8 of the mean rate |delta| / D
    delta = np.linalg.norm(sched.phase_offsets[1] - sched.phase_offsets[0], axis=-1)
    peak = np.linalg.norm(sched.evaluate(2.0)[1], axis=-1)
    np.testing.assert_allclose(peak, 15 / 8 * delta / 2.0, rtol=1e-12)


def test_geometry_follows_the_schedule():
    sched = _schedule()
    relaxed = replace(sched, min_separation=0.5)          # a validated schedule re-validates as itself
    assert relaxed.phases == sched.phases and np.array_equal(relaxed.phase_offsets, sched.phase_offsets)
    with pytest.raises(ValueError, match="closer than min_separation = 1.9 m"):
        replace(sched, min_separation=1.9)
    g = FormationGeometry(schedule=sched, K_z=2.0)
    assert not g.planar and g.n_errors == 4 and g.n_followers == 4 and g.min_separation == 1.0
    np.testing.assert_array_equal(g.offsets_array, sched.phase_offsets[0])
    np.testing.assert_array_equal(g.error_gains, np.tile([1.0, 1.0, 1.0, 2.0], (4, 1)))
    t = 0.9 + 0.05 * np.arange(21)                          # an NMPC horizon t + jT
    off, rate = g.desired_offsets(t)
    np.testing.assert_array_equal(off, sched.evaluate(t)[0])
    np.testing.assert_array_equal(rate, sched.evaluate(t)[1])
    thesis = FormationGeometry.thesis_v_shape()             # constant planar offsets: (N+1, n, 2) and zero rates
    assert thesis.planar and thesis.n_errors == 3 and FormationGeometry() == thesis
    off, rate = thesis.desired_offsets(t)
    assert off.shape == (21, 2, 2) and not np.any(rate)
    np.testing.assert_array_equal(off[7], [[-2.0, -2.0], [-2.0, 2.0]])
    g3 = FormationGeometry(offsets=((-2, -2, 1), (-2, 2, -1)), K_z=(1.0, 3.0))
    assert not g3.planar and g3.offsets == ((-2.0, -2.0, 1.0), (-2.0, 2.0, -1.0))
    np.testing.assert_allclose(g3.desired_distances, 3.0)
    np.testing.assert_array_equal(g3.K_array_3d[:, 3], [1.0, 3.0])


def test_min_distance_assignment_is_the_optimal_permutation(rng):
    for _ in range(5):
        a = FormationShape("a", rng.uniform(-6, 6, (5, 3)))
        b = FormationShape("b", rng.uniform(-6, 6, (5, 3)))
        sched = ShapeSchedule(((0, a), (10, b)), min_separation=1e-3)
        by_index = ShapeSchedule(((0, a), (10, b)), min_separation=1e-3, assignment="index")
        np.testing.assert_array_equal(by_index.slots[1], np.arange(5))
        cost = lambda perm: np.sum((a.offsets_array - b.offsets_array[list(perm)]) ** 2)       # noqa: E731
        best = min(itertools.permutations(range(5)), key=cost)
        np.testing.assert_array_equal(sched.slots[1], best)
        np.testing.assert_array_equal(sched.phase_offsets[1], b.offsets_array[list(best)])


def _grid_closest(sched, k, n_grid=4001):
    """Smallest pairwise distance (leader included) on a dense grid of transition k, its time and agents."""
    p = sched.phases[k]
    t = np.linspace(p.start, p.start + p.transition, n_grid)
    pos = np.concatenate([np.zeros(t.shape + (1, 3)), sched.offsets(t)], axis=1)              # leader first
    d = np.linalg.norm(pos[:, :, None] - pos[:, None], axis=-1)
    d[:, np.arange(pos.shape[1]), np.arange(pos.shape[1])] = np.inf
    j, a, b = np.unravel_index(np.argmin(d), d.shape)
    return d.min(), t[j], sorted((int(a) - 1, int(b) - 1))


def test_exact_closest_approach_matches_a_dense_time_grid():
    """The exact per-transition closest approach against all pairwise distances on a 1 ms grid."""
    phases = ((0, v_shape(6, 2.0)), (5, line_abreast(6, 2.0)), (12, diamond(6, 2.0)), (20, cone(6, 2.0)))
    sched = ShapeSchedule(phases, transition=4.0, min_separation=0.5)
    for k, (dist, _, _, _) in enumerate(sched.closest_approaches(), start=1):
        grid, _, _ = _grid_closest(sched, k)
        assert dist - 1e-12 <= grid <= dist + 1e-4
    # an interior closest approach (two followers passing each other 0.5 m apart), with its time and agents
    crossing = FormationShape("crossing", ((-2.5, 2.0), (-1.5, -2.0), (-6.0, 0.0)))
    sched = ShapeSchedule(((0, v_shape(3, 2.0)), (10, crossing)), transition=4.0, min_separation=0.1,
                          assignment="index")
    (dist, t_min, a, b), = sched.closest_approaches()
    grid, t_grid, agents = _grid_closest(sched, 1)
    assert 0.3 < dist < 0.6 and 10.5 < t_min < 13.5 and [a, b] == agents == [0, 1]
    assert dist - 1e-12 <= grid <= dist + 1e-4 and t_grid == pytest.approx(t_min, abs=2e-3)


# --- bad input ---------------------------------------------------------------------------------------------

def _swap(assignment="index", **kw):
    """Two followers swapping sides straight through each other (index assignment forces it)."""
    return ShapeSchedule(((0, v_shape(2, 2.0)), (10, FormationShape("swapped", v_shape(2, 2.0).offsets[::-1]))),
                         transition=4.0, min_separation=1.0, assignment=assignment, **kw)


@pytest.mark.parametrize("make, match", [
    (_swap, r"during the transition from phases\[0\] 'v' to phases\[1\] 'swapped' \(t = 10..14 s\) followers 0 "
            r"and 1 come 0 m apart at t = 12 s, closer than min_separation = 1 m"),
    (lambda: ShapeSchedule(((0, line_in_trail(1, 2.0)), (5, FormationShape("ahead", ((2.0, 0.0),))))),
     r"'line_in_trail' to phases\[1\] 'ahead' \(t = 5..8 s\) follower 0 and the leader come 0 m apart at t = 6.5 s"),
    (lambda: ShapeSchedule(((0, v_shape(3, 3.0)), (10, FormationShape("tight", ((-3, -.5), (-3, .5), (-3, 3))))),
                           min_separation=2.5),
     r"phases\[1\] shape 'tight' \(from t = 10 s\): offsets\[(\d)\] = \(-3, -?0.5, 0\) and offsets\[(\d)\] = "
     r"\(-3, -?0.5, 0\) put followers \1 and \2 1 m apart, closer than min_separation = 2.5 m"),
    (lambda: ShapeSchedule(((0, v_shape(3, 2.0)), (10, ring(3, 0.8)))),
     r"phases\[1\] shape 'circle' \(from t = 10 s\): offsets\[\d\] = .* puts follower \d 0.8 m from the leader's "
     r"spot \(0, 0, 0\), closer than min_separation = 1 m"),
    (lambda: ShapeSchedule(((0, v_shape(3)), (10, line_abreast(3)), (12, diamond(3)))),
     r"phases\[1\] \('line_abreast'\): its transition t = 10..13 s overlaps phases\[2\] \('diamond'\) starting at "
     r"t = 12 s"),
    (lambda: ShapeSchedule(((0, v_shape(3)), (20, line_abreast(3)), (10, diamond(3)))),
     r"phases\[2\] \('diamond'\) starts at t = 10 s, not after phases\[1\] \('line_abreast'\) at t = 20 s: the "
     r"phases must be in increasing time order"),
    (lambda: ShapeSchedule(((0, v_shape(3)), (0, line_abreast(3)))), r"increasing time order"),
    (lambda: ShapeSchedule(((0, v_shape(3)), (10, line_abreast(4)))),
     r"phases\[1\] shape 'line_abreast' has 4 followers but phases\[0\] shape 'v' has 3"),
    (lambda: ShapeSchedule(((0, v_shape(3), 2.0),)), r"phases\[0\].transition must be None or 0"),
    (lambda: ShapeSchedule(((0, v_shape(3)), ShapePhase(10, line_abreast(3), 0.0))),
     r"phases\[1\].transition must be > 0, got 0.0"),
    (lambda: ShapeSchedule(((0, v_shape(3)),), transition=-1), r"ShapeSchedule.transition must be > 0"),
    (lambda: ShapeSchedule(((0, v_shape(3)),), assignment="greedy"), r"assignment must be one of"),
    (lambda: ShapeSchedule(()), r"phases must be a non-empty list"),
    (lambda: ShapeSchedule((v_shape(3),)), r"phases\[0\] must be a ShapePhase or a \(start, shape"),
    (lambda: ShapeSchedule(((np.inf, v_shape(3)),)), r"phases\[0\].start must be finite"),
    (lambda: _schedule().evaluate([0.0, np.nan]), r"ShapeSchedule.evaluate: t must be finite"),
])
def test_schedule_rejects_bad_input(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_min_distance_assignment_avoids_the_swap_collision():
    sched = _swap("min_distance")                        # the same target slots, reassigned: nobody moves
    np.testing.assert_array_equal(sched.slots[1], [1, 0])
    assert not np.any(sched.evaluate(np.linspace(0, 20, 50))[1])


@pytest.mark.parametrize("kwargs, match", [
    (dict(schedule=_schedule(), offsets=((-2, -2, 0),) * 4), "either offsets or a schedule, not both"),
    (dict(schedule=_schedule(), min_separation=1.9), r"ShapeSchedule: during the transition from phases\[0\] 'v' "
                                                     r"to phases\[1\] 'line_abreast'"),
    (dict(schedule="V"), "schedule must be a ShapeSchedule or None, got str"),
    (dict(offsets=((-2, -2, 0), (-2, -1, 0)), min_separation=1.5),
     r"FormationGeometry.offsets\[0\] = \(-2, -2, 0\) and offsets\[1\] = \(-2, -1, 0\) "
     r"put followers 0 and 1 1 m apart, closer than min_separation = 1.5 m"),
    (dict(offsets=((-2, -2, 0.5), (0, 0, 0.5)), min_separation=1.0), r"offsets\[1\] = \(0, 0, 0.5\) puts "
                                                                     r"follower 1 0.5 m from the leader's spot"),
    (dict(offsets=((-2, -2, 0, 1),)), r"offsets must have shape \(n_followers, 2\) or \(n_followers, 3\)"),
    (dict(offsets=((-2, -2, 0),), K_z=0.0), r"K_z must be one positive value or 1"),
    (dict(offsets=((-2, -2, 0),), K_z=(1.0, 2.0)), r"K_z must be one positive value or 1"),
])
def test_geometry_rejects_bad_3d_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        FormationGeometry(**kwargs)


@pytest.mark.parametrize("call, match", [
    (lambda: follower_reference_horizon(np.zeros((11, 12)), np.zeros(12), np.zeros((5, 3)), 0.1),
     r"offset must have shape \(2,\) or \(3,\) or \(11, 2\) or \(11, 3\)"),
    (lambda: follower_reference_horizon(np.zeros((11, 12)), np.zeros(12), [1.0, 0, 0], 0.1, K=(1, 1, 1)),
     r"K must have 4 entries for 3-coordinate offsets \(diag\(K_x, K_y, K_psi, K_z\)\)"),
    (lambda: follower_reference_horizon(np.zeros((11, 12)), np.zeros(12), [1.0, 0, 0], 0.1, offset_rate=[0, 0]),
     r"offset_rate must have the shape of offset \(3,\), got shape \(2,\)"),
    (lambda: error_model(np.zeros(3), [1.0, 0, 0], [0, 0, 0], 0.0), r"e must end in 4 entries for 3-coordinate"),
    (lambda: error_model(np.zeros(4), [1.0, 0, 0], [0, 0], 0.0), r"v_leader_body must end in 3 entries"),
    (lambda: formation_error(np.zeros(12), np.zeros(12), [1.0]), r"offset must end in 2 \(x, y\) or 3"),
    (lambda: relative_position(np.zeros(12), np.zeros(12), dim=4), r"dim must be 2 \(x, y\) or 3"),
    (lambda: leader_velocity(np.zeros(12), dim=1), r"dim must be 2 \(x, y\) or 3 \(x, y, z\), got 1"),
])
def test_3d_functions_reject_mismatched_shapes(call, match):
    with pytest.raises(ValueError, match=match):
        call()
