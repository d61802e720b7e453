"""Closed loop of one trial (MODEL.md §8): the noise-free prediction
``delta_sim``, the stochastic simulation, and the modelled noise RMS (§10).

The closed loop is linear and time-invariant and starts at rest, so the prediction
is computed as convolutions instead of a per-step loop. With ``c`` the driver's
command and all signals zero before ``k = 0``:

    c = kappa~ * c + q,        q(k) = kappa0 x_hat(k - D | k - D)   (filter-then-predict)
    q = r_c * c(. - D - 1) + sum_ch alpha_ch[r_ch * world_ch] + alpha_v[target term]

where ``r_ch(t) = kappa0 A_bar^t M_ch`` are the estimator's Markov parameters (baby
steps ``kappa0 A_bar^i`` times giant steps ``A_bar^(jb) M_ch``, matrix products),
``world_ch`` the world's responses to ``c`` and to the recorded forcing, and
``alpha_v, alpha_e`` the fractional visual and vestibular delays. The scalar loop is
solved exactly as a power series: ``c = e / (1 - l)`` by Newton's iteration with FFT
products. The preview points are shifted copies of one target signal, so their
Markov sequences are summed into one look-ahead filter before convolving; the first
``N_p`` samples, where part of the preview window lies before the driver's first
measurement, are corrected exactly by an equivalent initial estimator state.

Measurements and the alternatives tried: docs/performance.md.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxdriver.experiment import DriverParams
from jaxdriver.lqg import (
    DriverGains,
    core_filter,
    driver_gains,
    extend_register,
    holding,
    register_buckets,
)
from jaxdriver.plant import (
    N_PLANT,
    Conditions,
    Sizes,
    TrialKind,
    driver_model,
    effective_preview,
    guard,
    guard_neuromuscular,
    split_delay,
    world_model,
)
from jaxdriver.riccati import solve_stein
from jaxdriver.sequences import (
    convolve,
    doubling,
    fft_size,
    fractional_delay,
    markov_block,
    markov_sequence,
    series_quotient,
)


class TrialSignals(NamedTuple):
    """Recorded inputs of one trial, each ``(N,)``, and the spectrum of the world's
    response to the forcing alone (``(4, fft_length // 2 + 1)``: y, psi, a_ve, w_ve with
    no steering), which does not depend on the driver."""

    f_t: jnp.ndarray
    f_v: jnp.ndarray
    f_v_dot: jnp.ndarray
    f_w: jnp.ndarray
    free: jnp.ndarray


def world_free_response(cond: Conditions, f_v, f_v_dot, f_w, Ts: float):
    """World outputs ``[y, psi, a_ve, w_ve]`` driven by the forcing with ``u = 0``."""
    world = world_model(cond, 1.0, 1.0, Ts)  # neuromuscular states stay at rest
    f = jnp.stack([jnp.zeros_like(f_v), f_v, f_v_dot, f_w], axis=1)

    def step(x, fk):
        return world.A @ x + world.B @ fk, world.C[:4] @ x + world.D[:4] @ fk

    _, out = jax.lax.scan(step, jnp.zeros(world.A.shape[0]), f)
    return out


def fft_length(n_samples: int, kind: TrialKind) -> int:
    """Transform length of a trial's convolutions: every product of two sequences of
    the trial's length and the preview window, delayed by the longest admissible delay
    (``d_max + n_long``), fits without wrapping."""
    sizes = kind.sizes
    return fft_size(2 * (n_samples + sizes.n_prev - 1) + sizes.d_max + sizes.n_long + 4)


def trial_signals(cond: Conditions, kind: TrialKind, f_t, f_v, f_v_dot, f_w, Ts: float
                  ) -> TrialSignals:
    arrays = [jnp.asarray(x, jnp.float64) for x in (f_t, f_v, f_v_dot, f_w)]
    free = world_free_response(cond, *arrays[1:], Ts)
    return TrialSignals(*arrays, jnp.fft.rfft(free.T, fft_length(free.shape[0], kind)))


class Prediction(NamedTuple):
    delta: jnp.ndarray  # (N,) world steering angle, noise-free
    command: jnp.ndarray  # (N,) driver command delta_hat
    ok: jnp.ndarray  # bool: Riccati solves converged, result finite


def _target_terms(gains: DriverGains, kind: TrialKind, F0, doubled):
    """Columns whose Markov sequences make the look-ahead filter and its start-up
    correction, plus its anticausal taps ``G(-s) = kappa0 w_s``; ``doubled`` is
    ``doubling(kappa0, A_bar, b)`` with ``b >= n_prev``."""
    n_prev = kind.sizes.n_prev
    MT = gains.M[:, :n_prev]
    # Preview points seen before the first measurement: x_corr = sum_{s>=1} A^s m_s,
    # m_s = sum_{n >= s} M_n F0(n - s).
    n = np.arange(n_prev)
    lag = n[:, None] - n[None, :]
    TF = jnp.where(lag >= 0, F0[np.clip(lag, 0, n_prev - 1)], 0.0)
    m = MT @ TF

    # w_0 = sum_n A^n M_n and u = sum_s A^s m_s (x_corr = u - m_0) by pairwise Horner:
    # sum_i A^i z_i = sum_i A^(2i) (z_2i + A z_(2i+1)), one product with each A^(2^j)
    # instead of n_prev sequential steps.
    rows, powers = doubled
    Z = jnp.stack([MT, m], axis=2)  # (n, n_prev, 2)
    Z = jnp.pad(Z, ((0, 0), (0, (1 << (n_prev - 1).bit_length()) - n_prev), (0, 0)))
    for P in powers:
        if Z.shape[1] == 1:
            break
        odd = Z[:, 1::2]
        Z = Z[:, 0::2] + (P @ odd.reshape(odd.shape[0], -1)).reshape(odd.shape)
    w0, u = Z[:, 0, 0], Z[:, 0, 1]
    # kappa0 w_s = sum_{n >= s} (kappa0 A^(n-s)) M_n, from the rows kappa0 A^t.
    Pm = rows[:n_prev, 0] @ MT  # Pm[t, n] = kappa0 A^t M_n
    s = np.arange(n_prev - 1, 0, -1)[:, None]  # S .. 1
    taps = jnp.where(n[None] >= s, Pm[np.clip(n[None] - s, 0, None), n[None]], 0.0)
    return w0, u - m[:, 0], taps.sum(1)


def lag_buckets(kind: TrialKind) -> tuple[int, ...]:
    """The lag-line lengths the estimator's responses run at, shortest first, the whole
    one last (``Strategy.lag_lines``): a member whose relative delay fits a shorter line
    gets the same responses from it (the slots beyond its lag are dead: nothing reads
    them and no innovation reaches the rest through them)."""
    sizes = kind.sizes
    return tuple(sorted({b for b in kind.strategy.lag_lines if b < sizes.n_long}
                        | {sizes.n_long}))


def register_sizes(kind: TrialKind, n_long: int) -> tuple[tuple[int, Sizes], ...]:
    """``(nb, sizes_nb)`` for each register length ``nb`` the responses run at on a lag
    line of ``n_long`` slots, shortest first (``Strategy.response_registers`` of the
    core DARE's lengths, ``lqg.register_buckets``): the sizes of a model whose preview
    rows and register end there (rows and entries beyond a member's measured points
    change nothing, MODEL.md §7). The register also holds ``ft~(k)`` for the LQR, ``a +
    1`` entries in with ``a <= n_long`` the visual channel's lag behind base time
    (``Sizes.for_trial``): on a short lag line a trial without preview needs 14 entries
    instead of the whole line's 33."""
    sizes = kind.sizes
    short = dataclasses.replace(sizes, n_long=n_long)
    if not sizes.n_reg:
        return ((0, short),)
    return tuple((nb, dataclasses.replace(short, n_prev=min(sizes.n_prev, nb - 1),
                                          n_reg=max(nb, n_long + 2)))
                 for nb in register_buckets(sizes, kind.strategy.response_registers))


def response_branch(registers, lengths, n_p, rel_lag):
    """Which responses a member runs (``estimator``'s branches): on the short lag line
    the shortest register that holds its preview points (``n_p + 3`` entries), else the
    lag line that holds its relative delay, with the whole register. A trial without
    target has one register, of none."""
    reg = holding([n for n, _ in registers], n_p)
    lag = jnp.sum(jnp.asarray(lengths) < rel_lag)
    return jnp.where(lag == 0, reg, len(registers) - 1 + lag)


def command_response(cond: Conditions, w_nm, z_nm, N: int, L: int, Ts: float):
    """Spectra (length-``L`` transforms) of the world's responses ``[y, psi, a_ve, w_ve,
    delta]`` to a command impulse, over ``N`` samples: outputs at ``t >= 1`` are ``C
    A^(t-1) B_u``. They depend on the vehicle and the neuromuscular parameters only, so a
    whole experiment computes them once per vehicle (``predict_experiment``). Parameters
    outside their physical range get the stand-in's (the trial is flagged anyway), so that
    no NaN reaches a gradient."""
    world = world_model(cond, *guard_neuromuscular(w_nm, z_nm), Ts)
    rows_w = markov_sequence(world.C, world.A, world.B[:, :1], N - 1)[:, :, 0]
    h_u = jnp.concatenate([jnp.zeros((1, 5)), rows_w])  # (N, 5)
    return jnp.fft.rfft(h_u.T, L)


class Estimator(NamedTuple):
    """The driver's side of a trial's closed loop, as sequences (``estimator``)."""

    p: DriverParams  # the parameters, guarded
    F0: jnp.ndarray | None  # (N + n_prev - 1,) the shifted target ft~; None without one
    R: jnp.ndarray  # (N, 5 or 7) Markov sequences of the estimator's columns
    anticausal: jnp.ndarray  # (n_prev - 1,) the look-ahead filter's anticausal taps
    kappa: jnp.ndarray  # (d_max,) the commands in flight
    D: jnp.ndarray  # base delay in samples
    q_v: jnp.ndarray  # (N,) measurement noise's effect on the command (0 without noise)
    ok: jnp.ndarray  # parameters admitted and Riccati solves converged


def estimator(p: DriverParams, cond: Conditions, sig: TrialSignals, kind: TrialKind,
               Ts: float, measurement=None) -> Estimator:
    """Gains and Markov sequences of one trial: the Riccati solves and the matrix
    work, with control flow (register and lag-line switches, while loops), so members
    and trials run it one at a time (lax.map)."""
    N = sig.f_t.shape[0]
    sizes = kind.sizes
    p, admitted = guard(p, kind, Ts)
    S = sizes.n_prev - 1
    F0 = None
    if kind.has_target:
        _, T_t = effective_preview(kind.uses_preview, p)
        F0 = fractional_delay(sig.f_t, T_t / Ts, N + S)  # ft~(i), i = 0 .. N+S-1

    # The estimator on the shortest register that holds the member's preview points
    # (with the shortest lag line), else on the shortest lag line that holds its
    # relative delay (with the whole register). The core covariance does not depend on
    # either: it is solved once, at its own register length (lqg.register_buckets),
    # and extended to the register the responses run at.
    def responses(kind_b, core_cov):
        model_b = driver_model(p, cond, kind_b, Ts)
        gains = driver_gains(model_b, p.q_delta, kind_b.sizes, core_cov)
        M = gains.M
        n_prev = kind_b.sizes.n_prev
        dist = model_b.dist
        cols = [
            -M[:, :n_prev].sum(1),  # y, through every preview point
            -M[:, :n_prev] @ dist,  # psi
            M[:, n_prev],  # a_ve
            M[:, n_prev + 1],  # w_ve
            gains.B_bar,  # past command
        ]
        anticausal = jnp.zeros(S)
        doubled = None
        if F0 is not None:
            b = max(markov_block(N, len(cols) + 2), 1 << (n_prev - 1).bit_length())
            doubled = doubling(gains.kappa0[None], gains.A_bar, b)
            w0, x_corr, taps = _target_terms(gains, kind_b, F0, doubled)
            cols += [w0, x_corr]
            # Taps for s = S .. 1; beyond this register's points they are zero.
            anticausal = jnp.concatenate([jnp.zeros(S - taps.shape[0]), taps])
        R = markov_sequence(gains.kappa0[None], gains.A_bar, jnp.stack(cols, axis=1), N,
                            doubled)[:, 0]
        q_v = jnp.zeros(N)
        if measurement is not None:  # measurement noise enters at the measurement time
            seen = jnp.concatenate([measurement[:, :n_prev],
                                    measurement[:, sizes.n_prev:]], axis=1)

            def kf(x, mv):
                x = gains.A_bar @ x + mv
                return x, gains.kappa0 @ x

            _, q_v = jax.lax.scan(kf, jnp.zeros(M.shape[0]), seen @ M.T)
        return R, anticausal, gains.kappa, gains.ok, q_v

    lengths = lag_buckets(kind)
    registers = register_sizes(kind, lengths[0])
    kind0 = dataclasses.replace(kind, sizes=dataclasses.replace(sizes, n_long=lengths[0]))
    model = driver_model(p, cond, kind0, Ts)
    short_lag = model.rel_lag <= lengths[0]
    # Register length of each response's core covariance: the short lag line's
    # registers, then the whole register for the longer lag lines (if any).
    targets = [r.n_reg for _, r in registers] + ([sizes.n_reg] if len(lengths) > 1 else [])

    def core_cov(nb):
        """The core covariance at register length ``nb``, extended to the register the
        responses run at, in that one's slot (the others zero)."""
        Pi, ok = core_filter(model, kind0.sizes, nb, nb)
        at = next(i for i, (n, _) in enumerate(registers) if n >= nb)
        fill = lambda i: extend_register(model, Pi, nb, targets[i])
        slots = [jnp.zeros((N_PLANT + 4 + n,) * 2) for n in targets]
        if len(targets) == len(registers):
            slots[at] = fill(at)
        else:
            long = len(targets) - 1
            slots[at], slots[long] = jax.lax.cond(
                short_lag, lambda: (fill(at), slots[long]), lambda: (slots[at], fill(long)))
        return tuple(slots), ok

    buckets = register_buckets(sizes, kind.strategy.core_registers)
    slots, core_ok = jax.lax.switch(holding(buckets, model.n_p),
                                    [functools.partial(core_cov, nb) for nb in buckets])
    branches = [functools.partial(responses, dataclasses.replace(kind, sizes=r),
                                  (slots[i], core_ok)) for i, (_, r) in enumerate(registers)]
    branches += [functools.partial(responses, dataclasses.replace(kind, sizes=dataclasses.replace(
        sizes, n_long=b)), (slots[-1], core_ok)) for b in lengths[1:]]
    index = response_branch(registers, lengths, model.n_p, model.rel_lag)
    R, anticausal, kappa, gains_ok, q_v = jax.lax.switch(index, branches)
    return Estimator(p, F0, R, anticausal, kappa, model.D, q_v, admitted & gains_ok)


def closed_loop(sig: TrialSignals, kind: TrialKind, Ts: float, h_spectra, est: Estimator,
                 process=None) -> Prediction:
    """The closed loop's convolutions and the command's series quotient, given the
    estimator's sequences: transforms and elementwise work only, no control flow, so a
    group's trials run it vmapped (each transform then takes the group's sequences in
    one call: a batch of 4 costs ~0.45 ms a sequence against 0.73 ms alone, length
    24,576, one core)."""
    N = sig.f_t.shape[0]
    sizes = kind.sizes
    L = fft_length(N, kind)
    if sig.free.shape[-1] != L // 2 + 1:
        raise ValueError("the trial signals were prepared for another trial kind "
                         "(trial_signals(cond, kind, ...) with this kind)")
    S = sizes.n_prev - 1
    p, F0, R, anticausal, kappa = est.p, est.F0, est.R, est.anticausal, est.kappa

    # Spectra of integer delays, z^-i on the transform's grid: gathers from the L-th
    # roots of unity, the exponent reduced mod L in integers (an exp per call costs
    # ~10x more).
    k = np.arange(L // 2 + 1)
    roots = np.exp((-2j * np.pi / L) * np.arange(L))

    def shift(i):
        return jnp.asarray(roots)[(k * i) % L]

    z_inv = roots[k]

    def delay_op(d):
        i, f = split_delay(d)
        return shift(i) * ((1 - f) + f * z_inv)

    alpha_v = delay_op(p.tau_vi / Ts)
    alpha_e = delay_op(p.tau_ve / Ts)
    F = lambda x: jnp.fft.rfft(x, L)
    r_y, r_psi, r_a, r_w = F(R[:, :4].T)
    h_y, h_psi, h_a, h_w, h_delta = h_spectra

    # Loop: the command's effect on itself, through the world and through the
    # driver's own knowledge of it (the last two short or shifted: in time).
    D = est.D
    j = jnp.arange(sizes.d_max)
    t = jnp.arange(N)
    kappa_seq = jnp.zeros(N).at[jnp.where(j < D, D - j, 0)].add(kappa)
    known = jnp.where(t > D, R[jnp.clip(t - D - 1, 0, N - 1), 4], 0.0)
    through_world = alpha_v * (r_y * h_y + r_psi * h_psi) + alpha_e * (r_a * h_a + r_w * h_w)

    # Exogenous drive: forcing through the world, target through the visual channel.
    free = sig.free
    drive = alpha_v * (r_y * free[0] + r_psi * free[1]) + alpha_e * (r_a * free[2] + r_w * free[3])
    if kind.has_target:
        # alpha_v [theta], theta(k) = (F0 * G)(k + S) - R_6(k): the whole drive is
        # transformed back S samples late, so no transform of theta is needed; the
        # product's first S samples (anticausal taps on the first S targets) and R_6
        # are taken out in time.
        G = jnp.concatenate([anticausal, R[:, 5]])
        F0_s, G_s = F(jnp.stack([F0, G]))
        drive = shift(S) * drive + alpha_v * F0_s * G_s
        early = jnp.convolve(F0[:S], anticausal)[:S]  # S = n_prev - 1 >= 2
        late_by = p.tau_vi / Ts
    tw, drive = jnp.fft.irfft(jnp.stack([through_world, drive]), L)
    tw = tw[:N]
    loop = tw + kappa_seq + known
    if kind.has_target:
        drive = (drive[S : S + N] - fractional_delay(R[:, 6], late_by)
                 - fractional_delay(early, late_by - S, N))
    else:
        drive = drive[:N]
    if process is not None:  # process noise enters the world, not the driver's knowledge
        drive = drive + convolve(tw, process, N) + est.q_v

    command = series_quotient(drive, (-loop).at[0].add(1.0), N)
    applied = command if process is None else command + process
    delta = jnp.fft.irfft(h_delta * F(applied), L)[:N]
    ok = est.ok & jnp.all(jnp.isfinite(delta))
    return Prediction(jnp.where(ok, delta, 0.0), jnp.where(ok, command, 0.0), ok)


def _loop(p: DriverParams, cond: Conditions, sig: TrialSignals, kind: TrialKind, Ts: float,
          noise=None):
    """One trial's closed loop; ``noise = (w, v)`` the driver noises, or None."""
    process, measurement = (None, None) if noise is None else noise
    est = estimator(p, cond, sig, kind, Ts, measurement)
    N = sig.f_t.shape[0]
    h_spectra = command_response(cond, p.w_nm, p.z_nm, N, fft_length(N, kind), Ts)
    return closed_loop(sig, kind, Ts, h_spectra, est, process)


def predict(p: DriverParams, cond: Conditions, sig: TrialSignals, kind: TrialKind,
            Ts: float) -> Prediction:
    """Noise-free closed-loop steering ``delta_sim`` of one trial (MODEL.md §8).

    Pure and jit/vmap-able in ``p``, ``cond`` and ``sig``; ``kind`` and ``Ts`` are
    static. Gradients flow to every parameter (delays and preview through their
    fractional parts, MODEL.md §9). Where a Riccati solve fails, ``ok`` is False and
    the signals are zero.
    """
    return _loop(p, cond, sig, kind, Ts)


def measurement_std(p: DriverParams, cond: Conditions, kind: TrialKind, Ts: float):
    """Per-sample standard deviations of the driver noises: ``(w, v)`` with ``v`` one
    per measurement row (0 for a masked preview point, whose gain is zero)."""
    model = driver_model(p, cond, kind, Ts)
    prec = model.precision
    v_std = jnp.where(prec > 0, 1.0 / jnp.sqrt(jnp.where(prec > 0, prec, 1.0)), 0.0)
    return jnp.sqrt(model.Qn[0, 0]), v_std


def simulate_noisy(p: DriverParams, cond: Conditions, sig: TrialSignals, kind: TrialKind,
                   Ts: float, key) -> Prediction:
    """Stochastic closed-loop simulation: driver process noise ``w`` on the command and
    measurement noises ``v`` (MODEL.md §7-8), drawn from ``key``."""
    N = sig.f_t.shape[0]
    w_std, v_std = measurement_std(p, cond, kind, Ts)
    kw, kv = jax.random.split(key)
    w = w_std * jax.random.normal(kw, (N,))
    v = v_std * jax.random.normal(kv, (N, v_std.shape[0]))
    return _loop(p, cond, sig, kind, Ts, noise=(w, v))


def noise_rms(p: DriverParams, cond: Conditions, kind: TrialKind, Ts: float):
    """Modelled noise amplitude (§4.2, §10): stationary RMS of ``delta`` produced by the
    driver noises in closed loop, from a discrete Lyapunov equation.

    The closed loop is written densely at real time: world, a buffer of past world
    outputs, the base-time estimate and a buffer of past commands.
    """
    sizes = kind.sizes
    p, admitted = guard(p, kind, Ts)
    model = driver_model(p, cond, kind, Ts)
    gains = driver_gains(model, p.q_delta, sizes)
    world = world_model(cond, p.w_nm, p.z_nm, Ts)
    n = model.Phi.shape[0]
    nb = sizes.d_max + sizes.n_long + 2  # output lags up to max(i_v, i_e) + 1
    nc = sizes.d_max + 1
    X0, OB, XI, CB = 0, 10, 10 + 4 * nb, 10 + 4 * nb + n
    ncl = CB + nc

    def lag_row(s, lag):
        buf = jnp.zeros(ncl).at[OB + s * nb + jnp.clip(lag - 1, 0, nb - 1)].set(1.0)
        now = jnp.zeros(ncl).at[X0:OB].set(world.C[s])
        return jnp.where(lag == 0, now, buf)

    y0, y1 = lag_row(0, model.i_v), lag_row(0, model.i_v + 1)
    p0, p1 = lag_row(1, model.i_v), lag_row(1, model.i_v + 1)
    dist = model.dist[:, None]
    vis = (1 - model.f_v) * (-y0 - dist * p0) + model.f_v * (-y1 - dist * p1)
    vest = jnp.stack([(1 - model.f_e) * lag_row(s, model.i_e) + model.f_e * lag_row(s, model.i_e + 1)
                      for s in (2, 3)])
    Z = jnp.concatenate([vis, vest])
    D = model.D
    # xi(k) = Xi X(k) + M v(k); c(k) = Crow X(k) + Cv v(k).
    Xi = gains.M @ Z
    Xi = Xi.at[:, XI:CB].add(gains.A_bar).at[:, CB + D].add(gains.B_bar)
    j = jnp.arange(sizes.d_max)
    kap = jnp.zeros(ncl).at[jnp.where(j < D, CB + D - j - 1, CB)].add(gains.kappa)
    Crow = gains.kappa0 @ Xi + kap
    Cv = gains.kappa0 @ gains.M

    A = jnp.zeros((ncl, ncl))
    A = A.at[X0:OB, X0:OB].set(world.A).at[X0:OB].add(jnp.outer(world.B[:, 0], Crow))
    for s in range(4):
        first = OB + s * nb
        A = A.at[first, X0:OB].set(world.C[s])
        A = A.at[first + 1 + jnp.arange(nb - 1), first + jnp.arange(nb - 1)].set(1.0)
    A = A.at[XI:CB].set(Xi)
    A = A.at[CB].set(Crow).at[CB + 1 + jnp.arange(nc - 1), CB + jnp.arange(nc - 1)].set(1.0)
    Bw = jnp.zeros(ncl).at[X0:OB].set(world.B[:, 0])
    Bv = jnp.zeros((ncl, Z.shape[0])).at[X0:OB].set(jnp.outer(world.B[:, 0], Cv))
    Bv = Bv.at[XI:CB].set(gains.M).at[CB].set(Cv)
    w_std, v_std = measurement_std(p, cond, kind, Ts)
    Q = w_std**2 * jnp.outer(Bw, Bw) + (Bv * v_std**2) @ Bv.T
    Sigma = solve_stein(A, Q)
    c = jnp.zeros(ncl).at[X0 + 4].set(1.0)  # world delta
    rms = jnp.sqrt(c @ Sigma @ c)
    ok = admitted & gains.ok & jnp.isfinite(rms)
    return jnp.where(ok, rms, 0.0), ok
