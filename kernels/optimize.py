"""Annealed optimiser kernels (Liu et al. 2021 / DexGraspNet): RMS-normalised gradient steps
(with Adam's bias correction of the running average, so early steps are not inflated),
Metropolis acceptance, and per-step resampling of each finger's contact candidates.

The iteration counter lives on the device (``it[0]``), so one iteration can be captured in a CUDA
graph and replayed; step size ``s0 * decay^floor(t / step_every)`` and temperature
``T0 * decay^floor(t / temp_every)`` are computed in the kernels.
"""

from __future__ import annotations

import warp as wp


@wp.func
def schedule(v0: float, decay: float, every: int, t: int):
    return v0 * wp.pow(decay, float(t // every))


@wp.func
def bias(mu: float, t: int):
    """Bias correction of the squared-gradient average after t + 1 updates (as in Adam)."""
    return 1.0 - wp.pow(mu, float(t + 1))


@wp.kernel
def _step_vec3(
    # Model:
    s0: float, decay: float, every: int, mu: float,
    it: wp.array(dtype=wp.int32),
    # Data in/out:
    x: wp.array(dtype=wp.vec3), g: wp.array(dtype=wp.vec3), ema: wp.array(dtype=wp.vec3),
):
    n = wp.tid()
    s = schedule(s0, decay, every, it[0])
    gg = g[n]
    e = mu * ema[n] + (1.0 - mu) * wp.cw_mul(gg, gg)
    ema[n] = e
    e = e / bias(mu, it[0])
    x[n] = x[n] - s * wp.cw_div(gg, wp.vec3(wp.sqrt(e[0]) + 1.0e-6, wp.sqrt(e[1]) + 1.0e-6, wp.sqrt(e[2]) + 1.0e-6))


@wp.kernel
def _step_quat(
    # Model:
    s0: float, decay: float, every: int, mu: float,
    it: wp.array(dtype=wp.int32),
    # Data in/out:
    x: wp.array(dtype=wp.quat), g: wp.array(dtype=wp.quat), ema: wp.array(dtype=wp.quat),
):
    n = wp.tid()
    s = schedule(s0, decay, every, it[0])
    out = wp.quat()
    e_out = wp.quat()
    for i in range(4):
        e = mu * ema[n][i] + (1.0 - mu) * g[n][i] * g[n][i]
        e_out[i] = e
        out[i] = x[n][i] - s * g[n][i] / (wp.sqrt(e / bias(mu, it[0])) + 1.0e-6)
    ema[n] = e_out
    x[n] = wp.normalize(out)


@wp.kernel
def _step_q(
    # Model:
    s0: float, decay: float, every: int, mu: float,
    it: wp.array(dtype=wp.int32),
    lower: wp.array(dtype=float), upper: wp.array(dtype=float),
    # Data in/out:
    x: wp.array2d(dtype=float), g: wp.array2d(dtype=float), ema: wp.array2d(dtype=float),
):
    n, j = wp.tid()
    s = schedule(s0, decay, every, it[0])
    e = mu * ema[n, j] + (1.0 - mu) * g[n, j] * g[n, j]
    ema[n, j] = e
    e = e / bias(mu, it[0])
    # projected step: joint angles stay within their limits
    x[n, j] = wp.clamp(x[n, j] - s * g[n, j] / (wp.sqrt(e) + 1.0e-6), lower[j], upper[j])


@wp.kernel
def _resample(
    # Model:
    seed: int, prob0: float, switch_until: int,
    cand_start: wp.array(dtype=wp.int32), cand_idx: wp.array(dtype=wp.int32),
    obj_cdf: wp.array3d(dtype=float), obj_count: wp.array2d(dtype=wp.int32),
    it: wp.array(dtype=wp.int32),
    # Data in:
    grasp_object: wp.array(dtype=wp.int32),
    # Data out:
    hand_sel: wp.array2d(dtype=wp.int32), obj_sel: wp.array2d(dtype=wp.int32),
):
    n, f = wp.tid()
    nf = hand_sel.shape[1]
    state = wp.rand_init(seed, (it[0] * hand_sel.shape[0] + n) * nf + f)
    # switching anneals linearly to zero at ``switch_until`` so each finger settles on a target
    prob = prob0 * wp.max(1.0 - float(it[0]) / float(switch_until), 0.0)
    if wp.randf(state) < prob:
        a = cand_start[f]
        b = cand_start[f + 1]
        hand_sel[n, f] = cand_idx[a + wp.randi(state, 0, b - a)]
    if wp.randf(state) < prob:
        o = grasp_object[n]
        k = obj_count[o, f]
        if k > 0:
            u = wp.randf(state)
            c = int(k - 1)
            for i in range(k - 1, -1, -1):
                if u <= obj_cdf[o, f, i]:
                    c = i
            obj_sel[n, f] = c


@wp.kernel
def _accept(
    # Model:
    seed: int, t0: float, decay: float, every: int,
    it: wp.array(dtype=wp.int32),
    # Data in:
    e_old: wp.array(dtype=float),
    p_old: wp.array(dtype=wp.vec3), r_old: wp.array(dtype=wp.quat), q_old: wp.array2d(dtype=float),
    gp_old: wp.array(dtype=wp.vec3), gr_old: wp.array(dtype=wp.quat), gq_old: wp.array2d(dtype=float),
    hs_old: wp.array2d(dtype=wp.int32), os_old: wp.array2d(dtype=wp.int32),
    # Data in/out:
    e_new: wp.array(dtype=float),
    p: wp.array(dtype=wp.vec3), r: wp.array(dtype=wp.quat), q: wp.array2d(dtype=float),
    gp: wp.array(dtype=wp.vec3), gr: wp.array(dtype=wp.quat), gq: wp.array2d(dtype=float),
    hs: wp.array2d(dtype=wp.int32), os: wp.array2d(dtype=wp.int32),
    accepted: wp.array(dtype=wp.int32),
):
    n = wp.tid()
    temp = schedule(t0, decay, every, it[0])
    state = wp.rand_init(seed + 7919, it[0] * e_new.shape[0] + n)
    u = wp.randf(state)
    en = e_new[n]
    ok = en == en and u < wp.exp(wp.min((e_old[n] - en) / temp, 0.0))  # rejects NaN energies
    if ok:
        accepted[n] = accepted[n] + 1
    else:
        e_new[n] = e_old[n]
        p[n] = p_old[n]
        r[n] = r_old[n]
        gp[n] = gp_old[n]
        gr[n] = gr_old[n]
        for j in range(q.shape[1]):
            q[n, j] = q_old[n, j]
            gq[n, j] = gq_old[n, j]
        for f in range(hs.shape[1]):
            hs[n, f] = hs_old[n, f]
            os[n, f] = os_old[n, f]


@wp.kernel
def _tick(it: wp.array(dtype=wp.int32)):
    it[0] = it[0] + 1

