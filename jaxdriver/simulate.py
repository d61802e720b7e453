"""Closed-loop simulation of a trial (MODEL.md §8): the noise-free prediction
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
import math
import operator
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxdriver.experiment import (
    PARAM_NAMES,
    PER_VEHICLE,
    SEARCH_BOUNDS,
    TRIALS,
    DriverParams,
    Experiment,
    TrialData,
    params_for_vehicle,
)
from jaxdriver.forcing import generate_forcing
from jaxdriver.lqg import (
    DriverGains,
    core_filter,
    driver_gains,
    extend_register,
    holding,
    register_buckets,
)
from jaxdriver.plant import (
    FAST,
    N_PLANT,
    Conditions,
    Sizes,
    Strategy,
    TrialKind,
    driver_model,
    effective_preview,
    guard,
    guard_neuromuscular,
    split_delay,
    world_model,
)
from jaxdriver.riccati import solve_stein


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


# ---------------------------------------------------------------------------
# Sequence tools.


def _doubling(C, A, b: int):
    """``(C A^i for i < b, [A^(2^j) for 2^j <= b])`` by doubling, ``b`` a power of two."""
    R = C[None]
    powers = [A]
    while R.shape[0] < b:
        R = jnp.concatenate([R, (R.reshape(-1, A.shape[0]) @ powers[-1]).reshape(R.shape)])
        powers.append(powers[-1] @ powers[-1])
    return R, powers


def markov_block(N: int, k: int) -> int:
    """Baby steps of ``markov_sequence``: a power of two near ``sqrt(N k)``, at most N."""
    b = 1 << max(0, round(math.log2(math.sqrt(N * k))))
    return min(b, 1 << (N.bit_length() - 1))


def markov_sequence(C, A, B, N: int, doubled=None):
    """Markov parameters ``C A^t B`` for ``t = 0..N-1``, shaped ``(N, p, k)``.

    Baby steps times giant steps: ``C A^(jb + i) B = (C A^i)(A^(jb) B)`` with ``b =
    markov_block(N, k)``. The rows ``C A^i`` (``i < b``, by doubling) and the columns
    ``A^(jb) B`` (``j < N/b``) cost ``~2 (b + N k / b) n^2`` flops instead of the
    ``2 N n^2`` of all rows ``C A^t``; one matrix product joins them. ``doubled``, where
    given, is ``_doubling(C, A, b')`` for some ``b' >= b``, shared with other users of
    the powers.
    """
    k = B.shape[1]
    b = markov_block(N, k)
    rows, powers = _doubling(C, A, b) if doubled is None else doubled
    rows, Ab = rows[:b], powers[b.bit_length() - 1]  # (b, p, n), A^b
    J = -(-N // b)

    def giant(Y, _):
        return Ab @ Y, Y

    _, cols = jax.lax.scan(giant, B, None, length=J)  # (J, n, k)
    n, p = A.shape[0], rows.shape[1]
    out = rows.reshape(b * p, n) @ cols.transpose(1, 0, 2).reshape(n, J * k)
    return out.reshape(b, p, J, k).transpose(2, 0, 1, 3).reshape(J * b, p, k)[:N]


def fft_size(n: int) -> int:
    """Smallest 2^a 3^b >= n. Lengths with factors of 5 come closer to n, but their
    transforms run slower here (24,300 = 2^2 3^5 5^2: 0.22 ms, 24,576 = 2^13 3: 0.19 ms)."""
    best = 1 << math.ceil(math.log2(max(n, 1)))
    p3 = 1
    while p3 < best:
        m = p3
        while m < n:
            m *= 2
        best = min(best, m)
        p3 *= 3
    return best


def _conv(a, b, n: int):
    """First ``n`` samples of the linear convolution of two sequences."""
    L = fft_size(a.shape[0] + b.shape[0])
    return jnp.fft.irfft(jnp.fft.rfft(a, L) * jnp.fft.rfft(b, L), L)[:n]


def series_inverse(a, N: int):
    """First N coefficients of ``1 / a(z)`` (``a[0] = 1``) by Newton's iteration,
    ``g <- g - g (a g - 1)``, which doubles the number of exact coefficients each step.
    From ``n/2`` exact coefficients to ``n``: ``a g - 1`` vanishes below ``n/2`` and only
    its coefficients ``n/2 .. n-1`` are needed (a middle product: a cyclic product of
    length ``n`` wraps only onto the low ones), and the correction is the first ``n/2``
    coefficients of ``g`` times those. Both products fit ``n`` points and share the
    transform of ``g``."""
    g = jnp.ones(1) / a[0]
    n = 1
    while n < N:
        n_old, n = n, min(2 * n, N)
        L = fft_size(n)
        G = jnp.fft.rfft(g, L)
        e = jnp.fft.irfft(jnp.fft.rfft(a[:n], L) * G, L)[n_old:n]
        g = jnp.concatenate([g, -jnp.fft.irfft(G * jnp.fft.rfft(e, L), L)[: n - n_old]])
    return g


def series_quotient(e, a, N: int):
    """First N coefficients of ``e(z) / a(z)`` (``a[0] != 0``), Karp and Markstein's way:
    the inverse ``g`` of ``a`` to ``n = ceil(N/2)`` coefficients only, then the quotient's
    halves ``q0 = g e mod z^n`` and ``q1 = g (e - a q0)[n:N]`` (the remainder vanishes
    below ``n``; a cyclic product of length ``L >= N`` wraps only onto those). Three
    products of length ``~N`` instead of the whole inverse's last step and a product of
    length ``2N``."""
    n = (N + 1) // 2
    g = series_inverse(a, n)
    L = fft_size(N)  # >= 2n - 1: q0 and q1 do not wrap either
    F = lambda x: jnp.fft.rfft(x, L)
    G = F(g)
    q0 = jnp.fft.irfft(G * F(e[:n]), L)[:n]
    rest = e[n:N] - jnp.fft.irfft(F(a[:N]) * F(q0), L)[n:N]
    return jnp.concatenate([q0, jnp.fft.irfft(G * F(rest), L)[: N - n]])


def fractional_delay(x, d, n_out: int | None = None):
    """``y(k) = x(k - d)`` with ``d = i + f`` samples: ``(1 - f) x(k - i) + f x(k - i - 1)``,
    zero outside ``x`` (MODEL.md §9). ``d`` may be negative (an advance)."""
    n_out = x.shape[0] if n_out is None else n_out
    i, f = split_delay(d)
    k = jnp.arange(n_out) - i

    def take(idx):
        ok = (idx >= 0) & (idx < x.shape[0])
        return jnp.where(ok, x[jnp.clip(idx, 0, x.shape[0] - 1)], 0.0)

    return (1 - f) * take(k) + f * take(k - 1)


# ---------------------------------------------------------------------------
# Prediction.


class Prediction(NamedTuple):
    delta: jnp.ndarray  # (N,) world steering angle, noise-free
    command: jnp.ndarray  # (N,) driver command delta_hat
    ok: jnp.ndarray  # bool: Riccati solves converged, result finite


def _target_terms(gains: DriverGains, kind: TrialKind, F0, doubled):
    """Columns whose Markov sequences make the look-ahead filter and its start-up
    correction, plus its anticausal taps ``G(-s) = kappa0 w_s``; ``doubled`` is
    ``_doubling(kappa0, A_bar, b)`` with ``b >= n_prev``."""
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
    """Which responses a member runs (``_estimator``'s branches): on the short lag line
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


class _Estimator(NamedTuple):
    """The driver's side of a trial's closed loop, as sequences (``_estimator``)."""

    p: DriverParams  # the parameters, guarded
    F0: jnp.ndarray | None  # (N + n_prev - 1,) the shifted target ft~; None without one
    R: jnp.ndarray  # (N, 5 or 7) Markov sequences of the estimator's columns
    anticausal: jnp.ndarray  # (n_prev - 1,) the look-ahead filter's anticausal taps
    kappa: jnp.ndarray  # (d_max,) the commands in flight
    D: jnp.ndarray  # base delay in samples
    q_v: jnp.ndarray  # (N,) measurement noise's effect on the command (0 without noise)
    ok: jnp.ndarray  # parameters admitted and Riccati solves converged


def _estimator(p: DriverParams, cond: Conditions, sig: TrialSignals, kind: TrialKind,
               Ts: float, measurement=None) -> _Estimator:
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
            doubled = _doubling(gains.kappa0[None], gains.A_bar, b)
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
    return _Estimator(p, F0, R, anticausal, kappa, model.D, q_v, admitted & gains_ok)


def _closed_loop(sig: TrialSignals, kind: TrialKind, Ts: float, h_spectra, est: _Estimator,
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
        drive = drive + _conv(tw, process, N) + est.q_v

    command = series_quotient(drive, (-loop).at[0].add(1.0), N)
    applied = command if process is None else command + process
    delta = jnp.fft.irfft(h_delta * F(applied), L)[:N]
    ok = est.ok & jnp.all(jnp.isfinite(delta))
    return Prediction(jnp.where(ok, delta, 0.0), jnp.where(ok, command, 0.0), ok)


def _loop(p: DriverParams, cond: Conditions, sig: TrialSignals, kind: TrialKind, Ts: float,
          noise=None):
    """One trial's closed loop; ``noise = (w, v)`` the driver noises, or None."""
    process, measurement = (None, None) if noise is None else noise
    est = _estimator(p, cond, sig, kind, Ts, measurement)
    N = sig.f_t.shape[0]
    h_spectra = command_response(cond, p.w_nm, p.z_nm, N, fft_length(N, kind), Ts)
    return _closed_loop(sig, kind, Ts, h_spectra, est, process)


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


# ---------------------------------------------------------------------------
# Whole experiments: trials of one kind are stacked; their estimators run one after the
# other (lax.map), their closed loops together (vmap). The estimator is not vmapped: a
# vmapped cond runs both branches, and the filter's steps over the relative delay
# (lqg.filter_covariance) would then all run for every member.


class TrialGroup(eqx.Module):
    """Trials sharing static structure (kind, length), stacked along axis 0."""

    kind: TrialKind = eqx.field(static=True)
    names: tuple[str, ...] = eqx.field(static=True)
    vehicles: tuple[str, ...] = eqx.field(static=True)
    cond: Conditions
    sig: TrialSignals


class PreparedExperiment(eqx.Module):
    """An experiment as arrays, ready for repeated predictions (one compile per kind)."""

    Ts: float = eqx.field(static=True)
    groups: tuple[TrialGroup, ...]

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(n for g in self.groups for n in g.names)

    @property
    def vehicles(self) -> tuple[str, ...]:
        return tuple(sorted({v for g in self.groups for v in g.vehicles}))


def prepare(experiment: Experiment, *, bounds: dict | None = None,
            strategy: Strategy = FAST) -> PreparedExperiment:
    """Group an experiment's trials by static structure; sizes come from ``bounds``
    (default: the identification search box), so one compiled prediction serves every
    parameter set inside them. ``strategy`` trades the estimator's run time against its
    compile time (``plant.Strategy``: ``FAST``, the default, or ``LEAN``); the results
    are the same to rounding."""
    Ts = experiment.Ts
    buckets: dict = {}
    for name, trial in experiment.trials.items():
        kind = TrialKind.of(trial.spec, Ts, bounds, strategy)
        buckets.setdefault((kind, trial.n_samples), []).append((name, trial))
    groups = []
    for (kind, _), members in buckets.items():
        conds = [Conditions.of(t.spec) for _, t in members]
        sigs = [trial_signals(c, kind, t.f_t, t.f_v, t.f_v_dot, t.f_w, Ts)
                for c, (_, t) in zip(conds, members)]
        stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)
        groups.append(TrialGroup(kind, tuple(n for n, _ in members),
                                 tuple(t.spec.vehicle_name for _, t in members),
                                 stack(conds), stack(sigs)))
    return PreparedExperiment(Ts, tuple(groups))


def params_by_vehicle(table: dict, vehicles) -> dict[str, DriverParams]:
    """Resolve a parameter table (values or per-vehicle objects) for each vehicle."""
    return {v: DriverParams.make(**params_for_vehicle(table, v)) for v in vehicles}


@jax.jit
def predict_experiment(params: dict[str, DriverParams], prepared: PreparedExperiment,
                       active: dict | None = None) -> dict[str, Prediction]:
    """``delta_sim`` of every trial; ``params`` maps vehicle name to parameters.

    Compiled once per ``prepared``'s structure (its arrays are arguments, not
    constants). Pure in ``params``: vmap (over a population axis of the fields), grad
    and jvp apply. ``active`` (trial name -> bool, data): a trial marked False skips
    its estimator (a ``cond``; under vmap over members both branches run) and comes
    back with ``ok = False`` and meaningless values; default every trial.
    """
    Ts = prepared.Ts
    out = {}
    responses = {}  # (vehicle, N, L): the world's command responses, once per vehicle
    for g in prepared.groups:
        N = g.sig.f_t.shape[1]
        L = fft_length(N, g.kind)
        for i, v in enumerate(g.vehicles):
            if (v, N, L) not in responses:
                cond_i = jax.tree.map(operator.itemgetter(i), g.cond)
                responses[v, N, L] = command_response(cond_i, params[v].w_nm, params[v].z_nm,
                                                      N, L, Ts)
        p = jax.tree.map(lambda *a: jnp.stack(a), *(params[v] for v in g.vehicles))
        h = jnp.stack([responses[v, N, L] for v in g.vehicles])
        if active is None:
            est = jax.lax.map(lambda a, kind=g.kind: _estimator(*a, kind, Ts),
                              (p, g.cond, g.sig))
        else:  # the cond about doubles the compile: only where trials are left out
            on = jnp.stack([jnp.asarray(active[n], bool) for n in g.names])

            def estimate(a, kind=g.kind):
                p_i, c_i, s_i, on_i = a
                run = lambda: _estimator(p_i, c_i, s_i, kind, Ts)
                skip = lambda: jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype),
                                            jax.eval_shape(run))
                return jax.lax.cond(on_i, run, skip)

            est = jax.lax.map(estimate, (p, g.cond, g.sig, on))
        pred = jax.vmap(functools.partial(_closed_loop, kind=g.kind, Ts=Ts))(
            g.sig, h_spectra=h, est=est)
        for i, name in enumerate(g.names):
            out[name] = jax.tree.map(operator.itemgetter(i), pred)
    return out


def parameter_columns(vehicles, free=PARAM_NAMES) -> tuple[tuple[str, str | None], ...]:
    """The columns of ``prediction_jacobian``: ``(name, vehicle)`` for each free
    parameter, in ``free``'s order; a parameter identified per vehicle (``PER_VEHICLE``)
    has one column per vehicle, the others one column (``vehicle = None``) that moves
    every vehicle's value together."""
    unknown = [n for n in free if n not in PARAM_NAMES]
    if unknown:
        raise ValueError(f"unknown parameter(s) {', '.join(unknown)}; known: "
                         + ", ".join(PARAM_NAMES))
    return tuple((n, v) for n in free
                 for v in (sorted(vehicles) if n in PER_VEHICLE else [None]))


@functools.partial(jax.jit, static_argnames=("free",))
def prediction_jacobian(params: dict[str, DriverParams], prepared: PreparedExperiment,
                        active: dict | None = None, *, free: tuple[str, ...] = PARAM_NAMES):
    """``delta_sim`` of every trial and its Jacobian ``d delta_sim / d theta``.

    ``theta`` are the ``parameter_columns(params, free)`` (shared parameters move every
    vehicle's value). Forward mode: one primal evaluation, the tangents of all columns
    batched against it, so each switch and while loop of the model runs only the
    member's own branch. The gradient of a scalar ``c(delta_sim)`` is ``J' dc/d delta``.

    Returns ``(predictions, jacobians)``: ``predictions`` as ``predict_experiment``'s,
    ``jacobians[name]`` shaped ``(N, n_columns)``, zero where the trial's prediction
    failed (``ok`` False). ``active``: as ``predict_experiment``'s.
    """
    columns = parameter_columns(params, free)

    def basis(name, vehicle):  # the tangent of column (name, vehicle)
        return {u: jax.tree.map(jnp.zeros_like, p)._replace(
            **{name: jnp.full_like(getattr(p, name), float(vehicle in (None, u)))})
            for u, p in params.items()}

    tangents = jax.tree.map(lambda *x: jnp.stack(x), *(basis(*c) for c in columns))

    def deltas(q):
        preds = predict_experiment(q, prepared, active)
        return {k: v.delta for k, v in preds.items()}, preds

    def push(t):
        _, dy, preds = jax.jvp(deltas, (params,), (t,), has_aux=True)
        return preds, dy

    preds, jac = jax.vmap(push, out_axes=(None, -1))(tangents)
    return preds, {k: jnp.where(preds[k].ok, J, 0.0) for k, J in jac.items()}


def predict_table(table: dict, experiment: Experiment) -> dict[str, Prediction]:
    """``delta_sim`` of every trial for one parameter table (values or per-vehicle
    objects), with array sizes that hold exactly these values."""
    prepared = prepare(experiment, bounds=_bounds_covering(table, experiment))
    params = params_by_vehicle(table, prepared.vehicles)
    return predict_experiment(params, prepared)


def generate_experiment(table: dict, *, trials=None, seed: int = 0, duration: float = 120.0,
                        Ts: float = 0.01, noise: bool = True) -> Experiment:
    """A synthetic experiment: Table 2 forcing drawn from ``seed`` and steering from the
    model with parameters ``table`` (driver noise on by default)."""
    names = list(TRIALS) if trials is None else list(trials)
    unknown = [n for n in names if n not in TRIALS]
    if unknown:
        raise ValueError(f"unknown trial(s) {', '.join(unknown)}; known: A1..A14")
    n_samples = round(duration / Ts)
    if n_samples < 2:
        raise ValueError(f"duration {duration} s is shorter than two samples at Ts={Ts}")
    key = jax.random.PRNGKey(seed)
    out = {}
    for name in names:
        spec = TRIALS[name]
        k_force, k_noise = jax.random.split(jax.random.fold_in(key, int(name[1:])))
        f = generate_forcing(k_force, spec, n_samples, Ts)
        out[name] = TrialData(spec, *(np.asarray(x) for x in (f.f_t, f.f_v, f.f_w, f.f_v_dot)))
    experiment = Experiment(Ts, out)
    prepared = prepare(experiment, bounds=_bounds_covering(table, experiment))
    params = params_by_vehicle(table, prepared.vehicles)
    for g in prepared.groups:
        for i, name in enumerate(g.names):
            cond, sig = jax.tree.map(operator.itemgetter(i), (g.cond, g.sig))
            p = params[g.vehicles[i]]
            if noise:
                k_noise = jax.random.fold_in(jax.random.PRNGKey(seed), 1000 + int(name[1:]))
                pred = _simulate_noisy_jit(p, cond, sig, g.kind, Ts, k_noise)
            else:
                pred = _predict_jit(p, cond, sig, g.kind, Ts)
            if not bool(pred.ok):
                raise ValueError(f"trial {name}: the driver model has no stabilising solution "
                                 "for these parameters")
            out[name].delta = np.asarray(pred.delta)
    return experiment


_predict_jit = jax.jit(predict, static_argnums=(3, 4))
_simulate_noisy_jit = jax.jit(simulate_noisy, static_argnums=(3, 4))


def _bounds_covering(table: dict, experiment: Experiment) -> dict:
    """The default search box, widened to hold the given parameter values."""
    bounds = dict(SEARCH_BOUNDS)
    vehicles = {t.spec.vehicle_name for t in experiment.trials.values()}
    for v in vehicles:
        for name, value in params_for_vehicle(table, v).items():
            lo, hi = bounds[name]
            bounds[name] = (min(lo, value), max(hi, value))
    return bounds


def map_population(fn, params, *args, batch_size: int = 1):
    """``fn(member, *args)`` for each member of a population (``params`` with a leading
    population axis on every leaf), results stacked along axis 0.

    The population is split evenly over the local devices (on the CPU one per core
    after ``jaxdriver.configure_cpu()``); on each device members run one at a time,
    or ``batch_size`` at a time vmapped. One at a time is the default: vmapped, a
    ``while_loop`` runs every member to the slowest one's iteration count and a ``cond``
    runs both branches (see ``predict_experiment``).
    ``args`` are shared by all members. Pure: jit and grad apply.
    """
    size = jax.tree.leaves(params)[0].shape[0]
    devices = jax.local_devices()[: max(1, min(len(jax.local_devices()), size))]
    per_device = -(-size // len(devices))
    pad = per_device * len(devices) - size
    if pad:  # copies of the last member fill the last device; dropped below
        params = jax.tree.map(lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], pad, 0)]),
                              params)

    def local(q, *a):
        b = min(batch_size, per_device)
        return jax.lax.map(lambda m: fn(m, *a), q, batch_size=b if b > 1 else None)

    if len(devices) > 1:
        mesh = jax.sharding.Mesh(np.array(devices), ("pop",))
        spec = jax.sharding.PartitionSpec
        local = jax.shard_map(local, mesh=mesh, in_specs=(spec("pop"),) + (spec(),) * len(args),
                           out_specs=spec("pop"), check_vma=False)
    out = local(params, *args)
    return jax.tree.map(lambda x: x[:size], out) if pad else out


@functools.partial(jax.jit, static_argnames=("batch_size",))
def predict_population(params: dict[str, DriverParams], prepared: PreparedExperiment,
                       active: dict | None = None, *, batch_size: int = 1
                       ) -> dict[str, Prediction]:
    """``predict_experiment`` for a population: each field of ``params`` has a leading
    population axis (see ``map_population``). Compiled once per shapes."""
    return map_population(predict_experiment, params, prepared, active,
                          batch_size=batch_size)


@functools.partial(jax.jit, static_argnames=("free", "batch_size"))
def jacobian_population(params: dict[str, DriverParams], prepared: PreparedExperiment,
                        active: dict | None = None, *, free: tuple[str, ...] = PARAM_NAMES,
                        batch_size: int = 1):
    """``prediction_jacobian`` for a population (see ``map_population``)."""
    return map_population(functools.partial(prediction_jacobian, free=free), params,
                          prepared, active, batch_size=batch_size)
