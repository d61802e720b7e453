"""Sequence numerics of the closed loop (MODEL.md §8): Markov parameters by baby and
giant steps, power-series inverses and quotients by Newton's iteration with FFT
products, transform lengths, and the fractional delay of MODEL.md §9. Pure JAX, static
lengths."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from jaxdriver.plant import split_delay


def doubling(C, A, b: int):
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
    given, is ``doubling(C, A, b')`` for some ``b' >= b``, shared with other users of
    the powers.
    """
    k = B.shape[1]
    b = markov_block(N, k)
    rows, powers = doubling(C, A, b) if doubled is None else doubled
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


def convolve(a, b, n: int):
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
