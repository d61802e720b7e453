"""Dense numpy/scipy reference of the Nash & Cole driver steering model (MODEL.md).

An independent test oracle and benchmark baseline for ``jaxdriver``: it imports neither
jax nor jaxdriver. It is written to be obviously correct, not fast: the driver's internal
model is the dense augmented discrete state space of MODEL.md §7 (continuous plant and
forcing filters ZOH-discretised together, an explicit target register and explicit delay
lines), the gains come from ``scipy.linalg.solve_discrete_are``, and the closed loop is
one dense LTI system simulated by ``scipy.signal.dlsim``.

Integer grid only: ``tau_vi, tau_ve, T_p, T_t`` must be multiples of ``Ts``.

Conventions
-----------
``params``: dict of floats ``q_delta, V_a, V_w, V_p, W, tau_vi, tau_ve, T_t, T_p, w_nm,
z_nm`` (already resolved for the vehicle). ``vehicle``: dict ``m, l_f, l_r, C_f, C_r, I,
G, U`` (SI, N/rad; ``delta`` is the handwheel angle). ``signals``: dict of length-N
arrays ``f_t, f_v, f_v_dot, f_w`` sampled at ``Ts``.

Internal-model state (MODEL.md §7), in this order:
  continuous part (26): v, w, y, psi, delta, delta', SCC (2), otoliths (2),
      H_ft (4), H_fv (6), H_fw (6);
  target register: ft~(k - d_vi) .. ft~(k + N_p);
  delay lines: y(k-1)..y(k-d_vi), psi(k-1)..psi(k-d_vi),
      a_ve(k-1)..a_ve(k-d_ve), w_ve(k-1)..w_ve(k-d_ve).
Measurements: e_n(k - d_vi), n = 0..N_p, then a_ve(k - d_ve), w_ve(k - d_ve).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla
import scipy.signal as sig

T_REF = 0.01  # s; every noise amplitude is a std per sample at T_REF (MODEL.md §1)
NO_PREVIEW_T_P = 0.1  # s; preview horizon of no-preview / no-target trials (§4.2 step 1)
GRID_TOL = 1e-9  # relative slack when converting times to integer sample counts

# Vestibular transfer functions, eqs. 6-7: H = num(s) / den(s).
SCC_NUM = np.array([458.4, 0.0, 0.0])
SCC_DEN = np.polymul([80.0, 1.0], [5.73, 1.0])
OTO_NUM = 0.4 * np.array([10.0, 1.0])
OTO_DEN = np.polymul([5.0, 1.0], [0.016, 1.0])

# Forcing-function filters, eqs. 9-11.
FT_HIGHPASS = 0.1  # rad/s
FT_LOWPASS = 2.0  # rad/s
FVW_LOWPASS = 3.0  # rad/s

# World (vehicle + neuromuscular + SCC + otoliths) state indices.
IV, IW, IY, IPSI, IDELTA, IDDELTA = range(6)
ISCC = slice(6, 8)
IOTO = slice(8, 10)
N_WORLD = 10
# World inputs, held over each sample (MODEL.md §8).
IN_U, IN_FV, IN_FVD, IN_FW = range(4)
# World output rows of ``_world_continuous``.
OUT_NAMES = ("y", "psi", "delta", "a_ve", "w_ve")
OY, OPSI, ODELTA, OAVE, OWVE = range(5)


# --------------------------------------------------------------------------- forcing


def forcing_filters(U: float) -> dict:
    """Continuous state spaces ``(A, B, C, D)`` of H_ft, H_fv, H_fw (eqs. 9-11, MODEL.md §4).

    Keys ``"t", "v", "w"``. H_fw depends on the speed ``U``.
    """
    den_t = np.polymul(
        np.polymul([1.0, FT_HIGHPASS], [1.0, FT_HIGHPASS]),
        np.polymul([1.0, FT_LOWPASS], [1.0, FT_LOWPASS]),
    )
    num_t = np.array([FT_LOWPASS**2, 0.0, 0.0])  # s^2 * 2^2
    lowpass_den = np.polymul([1.0, FVW_LOWPASS], [1.0, FVW_LOWPASS])
    den_vw = np.polymul(lowpass_den, den_t)
    num_v = FVW_LOWPASS**2 * np.polymul(num_t, [1.0, 0.0])  # (3/(s+3))^2 s H_ft
    num_w = FVW_LOWPASS**2 / U * np.polymul(num_t, [1.0, 0.0, 0.0])  # (3/(s+3))^2 s^2/U H_ft
    return {
        "t": sig.tf2ss(num_t, den_t),
        "v": sig.tf2ss(num_v, den_vw),
        "w": sig.tf2ss(num_w, den_vw),
    }


def discretize_forcing(U: float, Ts: float) -> dict:
    """ZOH discretisation ``(Ad, Bd, C, D)`` of each forcing filter at ``Ts``."""
    return {
        key: sig.cont2discrete(ss, Ts, method="zoh")[:4] for key, ss in forcing_filters(U).items()
    }


def generate_forcing(
    rng: np.random.Generator, W_t: float, W_v: float, W_w: float, U: float, N: int, Ts: float
) -> dict:
    """Sampled forcing functions of one trial (MODEL.md §4).

    White noise of per-sample std ``W * sqrt(T_REF / Ts)`` is held over each sample into the
    exactly discretised filter, ``x(0) = 0``, output ``C x(k)``. The noise is drawn for every
    filter (t, v, w in that order) even at zero amplitude, so that the stream does not depend
    on the amplitudes. ``f_v_dot = C A x`` with the continuous ``A`` (relative degree 3).
    """
    cont = forcing_filters(U)
    disc = discretize_forcing(U, Ts)
    scale = np.sqrt(T_REF / Ts)
    out = {}
    for key, amp in (("t", W_t), ("v", W_v), ("w", W_w)):
        noise = amp * scale * rng.standard_normal(N)
        Ad, Bd, C, _ = disc[key]
        x = np.zeros((N, Ad.shape[0]))
        for k in range(N - 1):
            x[k + 1] = Ad @ x[k] + Bd[:, 0] * noise[k]
        out["f_" + key] = x @ C[0]
        if key == "v":
            out["f_v_dot"] = x @ (C @ cont["v"][0])[0]
    return out


# --------------------------------------------------------------------------- plant


def _steps(value: float, Ts: float, name: str) -> int:
    n = round(value / Ts)
    if abs(value / Ts - n) > GRID_TOL * max(1.0, abs(value / Ts)):
        raise ValueError(f"{name} = {value} is not a multiple of Ts = {Ts} (integer grid only)")
    return int(n)


def grid(params: dict, W_t: float, preview: bool, Ts: float) -> dict:
    """Integer sample counts ``d_vi, d_ve, N_p, N_t`` of a trial (MODEL.md §1, §5).

    Trials without preview or without a target use ``T_p = 0.1 s`` and ``T_t = 0``.
    """
    uses_preview = preview and W_t > 0
    T_p = params["T_p"] if uses_preview else NO_PREVIEW_T_P
    T_t = params["T_t"] if uses_preview else 0.0
    g = {
        "d_vi": _steps(params["tau_vi"], Ts, "tau_vi"),
        "d_ve": _steps(params["tau_ve"], Ts, "tau_ve"),
        "N_p": _steps(T_p, Ts, "T_p"),
        "N_t": _steps(T_t, Ts, "T_t"),
    }
    if g["d_vi"] < 0 or g["d_ve"] < 0 or g["N_p"] < 0:
        raise ValueError(f"delays and preview horizon must be >= 0, got {g}")
    return g


def _world_continuous(vehicle: dict, params: dict):
    """Continuous world (MODEL.md §2-3, §8): ``x' = A x + B f``, outputs ``C x + D f``.

    State ``[v, w, y, psi, delta, delta', x_scc(2), x_oto(2)]``; inputs
    ``f = [u, f_v, f_v', f_w]``; outputs ``[y, psi, delta, a_ve, w_ve]``.
    """
    m, a, b = vehicle["m"], vehicle["l_f"], vehicle["l_r"]
    Cf, Cr, I, G, U = vehicle["C_f"], vehicle["C_r"], vehicle["I"], vehicle["G"], vehicle["U"]
    w_nm, z_nm = params["w_nm"], params["z_nm"]
    As, Bs, Cs, Ds = sig.tf2ss(SCC_NUM, SCC_DEN)
    Ao, Bo, Co, Do = sig.tf2ss(OTO_NUM, OTO_DEN)
    assert Do[0, 0] == 0.0  # the otoliths are strictly proper: a_ve is a state function

    nx = N_WORLD
    ncol = nx + 4  # rows below are over [state, inputs]

    def unit(i):
        e = np.zeros(ncol)
        e[i] = 1.0
        return e

    def inp(j):
        return unit(nx + j)

    v_dot = (
        -(Cf + Cr) / (m * U) * unit(IV)
        + ((b * Cr - a * Cf) / (m * U) - U) * unit(IW)
        + Cf / (m * G) * unit(IDELTA)
    )
    w_dot = (
        (b * Cr - a * Cf) / (I * U) * unit(IV)
        - (a**2 * Cf + b**2 * Cr) / (I * U) * unit(IW)
        + a * Cf / (I * G) * unit(IDELTA)
    )
    # The driver feels the total motion: r = w + f_w and a_y = v' + f_v' + U r (MODEL.md §2).
    r = unit(IW) + inp(IN_FW)
    a_y = v_dot + inp(IN_FVD) + U * r

    M = np.zeros((nx, ncol))
    M[IV] = v_dot
    M[IW] = w_dot
    M[IY] = unit(IV) + U * unit(IPSI) + inp(IN_FV)
    M[IPSI] = r
    M[IDELTA] = unit(IDDELTA)
    M[IDDELTA] = w_nm**2 * (inp(IN_U) - unit(IDELTA)) - 2 * z_nm * w_nm * unit(IDDELTA)
    M[ISCC] = np.outer(Bs[:, 0], r)
    M[ISCC, ISCC] += As
    M[IOTO] = np.outer(Bo[:, 0], a_y)
    M[IOTO, IOTO] += Ao

    out = np.zeros((len(OUT_NAMES), ncol))
    out[OY] = unit(IY)
    out[OPSI] = unit(IPSI)
    out[ODELTA] = unit(IDELTA)
    out[OAVE, IOTO] = Co[0]
    out[OWVE] = Ds[0, 0] * r  # the canals are biproper: w_ve feeds r through
    out[OWVE, ISCC] += Cs[0]
    return M[:, :nx], M[:, nx:], out[:, :nx], out[:, nx:]


def world(vehicle: dict, params: dict, Ts: float):
    """Discrete world ``(Ad, Bd, C, D)`` at ``Ts`` (MODEL.md §8), starting at rest.

    ZOH with held inputs ``[u, f_v, f_v', f_w]``; outputs ``[y, psi, delta, a_ve, w_ve]``
    (``w_ve`` has direct feedthrough of ``f_w``). State order as ``_world_continuous``.
    """
    return sig.cont2discrete(_world_continuous(vehicle, params), Ts, method="zoh")[:4]


def _internal_continuous(vehicle: dict, params: dict):
    """The driver's continuous plant: world driven by the forcing filters (MODEL.md §7).

    State ``[world(10), x_ft(4), x_fv(6), x_fw(6)]``; inputs ``[u, w_v, w_w, w_t]``;
    outputs ``[y, psi, delta, a_ve, w_ve, C_ft x_ft]``.
    """
    Aw, Bw, Cw, Dw = _world_continuous(vehicle, params)
    assert not Dw[:, IN_U].any()  # no output feeds u through: no algebraic loop
    filt = forcing_filters(vehicle["U"])
    (At, Bt, Ct, _), (Av, Bv, Cv, _), (Aww, Bww, Cww, _) = filt["t"], filt["v"], filt["w"]
    nt, nv, nw = At.shape[0], Av.shape[0], Aww.shape[0]
    nf = nt + nv + nw
    st, sv, sw = slice(0, nt), slice(nt, nt + nv), slice(nt + nv, nf)
    # World disturbance inputs [f_v, f_v', f_w] as functions of the filter states.
    S = np.zeros((3, nf))
    S[0, sv] = Cv[0]
    S[1, sv] = (Cv @ Av)[0]  # C B = 0 (relative degree 3), so f_v' is a state function
    S[2, sw] = Cww[0]
    assert abs((Cv @ Bv)[0, 0]) == 0.0

    n = N_WORLD + nf
    A = np.zeros((n, n))
    A[:N_WORLD, :N_WORLD] = Aw
    A[:N_WORLD, N_WORLD:] = Bw[:, 1:] @ S
    A[N_WORLD:, N_WORLD:] = sla.block_diag(At, Av, Aww)
    B = np.zeros((n, 4))  # columns [u, w_v, w_w, w_t]
    B[:N_WORLD, 0] = Bw[:, IN_U]
    B[N_WORLD + sv.start : N_WORLD + sv.stop, 1] = Bv[:, 0]
    B[N_WORLD + sw.start : N_WORLD + sw.stop, 2] = Bww[:, 0]
    B[N_WORLD + st.start : N_WORLD + st.stop, 3] = Bt[:, 0]
    C = np.zeros((len(OUT_NAMES) + 1, n))
    C[: len(OUT_NAMES), :N_WORLD] = Cw
    C[: len(OUT_NAMES), N_WORLD:] = Dw[:, 1:] @ S
    C[-1, N_WORLD + st.start : N_WORLD + st.stop] = Ct[0]
    return A, B, C


def _delay_line(A, start: int, d: int, src: np.ndarray) -> np.ndarray:
    """Fill rows ``start..start+d-1`` of ``A`` as a delay line fed by row ``src``
    (entry i holds s(k-1-i)); return the row giving s(k-d)."""
    if d == 0:
        return src.copy()
    A[start] = src
    for i in range(1, d):
        A[start + i, start + i - 1] = 1.0
    row = np.zeros(A.shape[1])
    row[start + d - 1] = 1.0
    return row


def _layout(g: dict, n_c: int, register_extra: int) -> dict:
    """Start indices of the augmented internal-model blocks."""
    L = g["d_vi"] + g["N_p"] + 1 + register_extra
    lay = {"reg": n_c, "L": L}
    lay["y"] = n_c + L
    lay["psi"] = lay["y"] + g["d_vi"]
    lay["a_ve"] = lay["psi"] + g["d_vi"]
    lay["w_ve"] = lay["a_ve"] + g["d_ve"]
    lay["n"] = lay["w_ve"] + g["d_ve"]
    return lay


def internal_model(
    params: dict,
    vehicle: dict,
    W_t: float,
    W_v: float,
    W_w: float,
    preview: bool,
    Ts: float,
    *,
    register_extra: int = 0,
):
    """The driver's dense augmented discrete internal model (MODEL.md §7).

    Returns ``(A, B, G, C, Qn, Rn, c_e0)``: ``x(k+1) = A x + G [u + w, w_v, w_w, w_t]``
    (``G`` the ZOH input columns of ``[u, w_v, w_w, w_t]``, ``B = G[:, :1]``), measurements
    ``z = C x + v`` (rows ``e_n(k - d_vi)``, n = 0..N_p, then ``a_ve(k - d_ve)``,
    ``w_ve(k - d_ve)``), per-sample noise covariances ``Qn`` (4x4) and ``Rn``, and the LQR
    error row ``e_0(k) = ft~(k) - y(k) = c_e0 x`` (eq. 2).

    ``register_extra`` appends that many unmeasured entries ft~(k + N_p + 1) .. to the
    target register (same steering, MODEL.md §7; for fixed-shape comparisons).
    """
    g = grid(params, W_t, preview, Ts)
    d_vi, d_ve, N_p = g["d_vi"], g["d_ve"], g["N_p"]
    U = vehicle["U"]
    Ac, Bc, Cc = _internal_continuous(vehicle, params)
    Ad, Bd = sig.cont2discrete((Ac, Bc, Cc, np.zeros((Cc.shape[0], 4))), Ts, method="zoh")[:2]
    n_c = Ac.shape[0]
    if register_extra < 0:
        raise ValueError(f"register_extra must be >= 0, got {register_extra}")
    lay = _layout(g, n_c, register_extra)
    n = lay["n"]

    A = np.zeros((n, n))
    A[:n_c, :n_c] = Ad
    G = np.zeros((n, 4))
    G[:n_c] = Bd

    def cont_row(i):
        row = np.zeros(n)
        row[:n_c] = Cc[i]
        return row

    # Target register: entry j holds ft~(k - d_vi + j); the target filter leads by L - d_vi.
    reg, L = lay["reg"], lay["L"]
    for j in range(L - 1):
        A[reg + j, reg + j + 1] = 1.0
    A[reg + L - 1] = cont_row(len(OUT_NAMES))

    y_del = _delay_line(A, lay["y"], d_vi, cont_row(OY))
    psi_del = _delay_line(A, lay["psi"], d_vi, cont_row(OPSI))
    ave_del = _delay_line(A, lay["a_ve"], d_ve, cont_row(OAVE))
    wve_del = _delay_line(A, lay["w_ve"], d_ve, cont_row(OWVE))

    C = np.zeros((N_p + 3, n))
    for p in range(N_p + 1):
        C[p] = -y_del - p * U * Ts * psi_del  # eq. 1
        C[p, reg + p] += 1.0
    C[N_p + 1] = ave_del
    C[N_p + 2] = wve_del

    c_e0 = -cont_row(OY)
    c_e0[reg + d_vi] += 1.0

    scale = T_REF / Ts
    Qn = np.diag([params["W"] ** 2, W_v**2, W_w**2, W_t**2]) * scale
    Rn = (
        np.diag(np.r_[np.full(N_p + 1, params["V_p"] ** 2), params["V_a"] ** 2, params["V_w"] ** 2])
        * scale
    )
    return A, G[:, :1].copy(), G, C, Qn, Rn, c_e0


# --------------------------------------------------------------------------- gains


def lqg_gains(A, B, G, C, Qn, Rn, c_e0, q_delta: float):
    """LQR gain ``K`` (eq. 2, ``q_e = 1``) and current-estimator Kalman gain ``M`` (eqs. 3-4).

    ``delta_hat = -K x_hat(k|k)``; ``x_hat(k|k) = x_hat(k|k-1) + M (z - C x_hat(k|k-1))``
    with ``M = P C' (C P C' + R)^-1`` and ``P`` the stabilising solution of the filter DARE.
    """
    Q = np.outer(c_e0, c_e0)
    R = np.array([[q_delta]])
    X = sla.solve_discrete_are(A, B, Q, R)
    K = np.linalg.solve(R + B.T @ X @ B, B.T @ X @ A)
    P = sla.solve_discrete_are(A.T, C.T, G @ Qn @ G.T, Rn)
    S = C @ P @ C.T + Rn
    M = np.linalg.solve(S, C @ P).T  # S symmetric: (P C' S^-1)' = S^-1 C P
    return K, M


def gains(
    params: dict,
    vehicle: dict,
    W_t: float,
    W_v: float,
    W_w: float,
    preview: bool,
    Ts: float,
    *,
    register_extra: int = 0,
):
    """``(K, M)`` of the trial's internal model (MODEL.md §7); see ``lqg_gains``."""
    model = internal_model(
        params, vehicle, W_t, W_v, W_w, preview, Ts, register_extra=register_extra
    )
    return lqg_gains(*model, params["q_delta"])


# --------------------------------------------------------------------------- closed loop


def shifted_target(f_t: np.ndarray, N_t: int, index: np.ndarray) -> np.ndarray:
    """``ft~(index) = f_t(index - N_t)``, 0 outside the record at both ends (MODEL.md §5)."""
    j = np.asarray(index) - N_t
    inside = (j >= 0) & (j < len(f_t))
    return np.where(inside, f_t[np.clip(j, 0, len(f_t) - 1)], 0.0)


def _world_with_delays(vehicle: dict, params: dict, g: dict, Ts: float):
    """World plus the delay lines of its measured outputs.

    Returns ``(A, B, Zx, Zf)``: state ``[world(10), y, psi (d_vi each), a_ve, w_ve (d_ve
    each)]``, inputs ``[u, f_v, f_v', f_w]``, and ``[y(k-d_vi), psi(k-d_vi), a_ve(k-d_ve),
    w_ve(k-d_ve)] = Zx x + Zf f``.
    """
    Adw, Bdw, Cdw, Ddw = world(vehicle, params, Ts)
    d_vi, d_ve = g["d_vi"], g["d_ve"]
    n = N_WORLD + 2 * d_vi + 2 * d_ve
    # Stack [A | B] so that a line fed through the f_w feedthrough of w_ve keeps that term.
    AB = np.zeros((n, n + 4))
    AB[:N_WORLD, :N_WORLD] = Adw
    AB[:N_WORLD, n:] = Bdw
    Z = np.zeros((4, n + 4))
    start = N_WORLD
    for row, (o, d) in enumerate(((OY, d_vi), (OPSI, d_vi), (OAVE, d_ve), (OWVE, d_ve))):
        src = np.zeros(n + 4)
        src[:N_WORLD] = Cdw[o]
        src[n:] = Ddw[o]
        Z[row] = _delay_line(AB, start, d, src)
        start += d
    assert not Z[:, n + IN_U].any()
    return AB[:, :n], AB[:, n:], Z[:, :n], Z[:, n:]


def closed_loop(
    params: dict,
    vehicle: dict,
    W_t: float,
    W_v: float,
    W_w: float,
    preview: bool,
    Ts: float,
    *,
    model=None,
    gain=None,
) -> dict:
    """One dense LTI closed loop: world + world delay lines + estimator (MODEL.md §7-8).

    State ``[world(10), world delay lines, x_hat(k|k-1)]``. Exogenous input ``s = [f_v,
    f_v', f_w, ft~(k - d_vi + n) for n = 0..N_p]``; noise inputs ``w`` (added to u) and
    ``v`` (added to z). Returns dict with ``A, B_s, B_w, B_v, c_delta`` (``delta(k) =
    c_delta x(k)``, no feedthrough) and ``grid``.
    """
    g = grid(params, W_t, preview, Ts)
    N_p, U = g["N_p"], vehicle["U"]
    if model is None:
        model = internal_model(params, vehicle, W_t, W_v, W_w, preview, Ts)
    Ai, Bi, _, Ci, _, _, _ = model
    K, M = lqg_gains(*model, params["q_delta"]) if gain is None else gain
    Aw, Bw, Zx, Zf = _world_with_delays(vehicle, params, g, Ts)
    nw, ni = Aw.shape[0], Ai.shape[0]
    ns = 3 + N_p + 1

    # z = T [y_del, psi_del, ave_del, wve_del] + P [ft~ inputs] (eq. 1 and MODEL.md §6).
    T = np.zeros((N_p + 3, 4))
    T[: N_p + 1, 0] = -1.0
    T[: N_p + 1, 1] = -np.arange(N_p + 1) * U * Ts
    T[N_p + 1, 2] = 1.0
    T[N_p + 2, 3] = 1.0
    zx = T @ Zx
    zs = np.zeros((N_p + 3, ns))
    zs[:, :3] = T @ Zf[:, 1:]
    zs[: N_p + 1, 3:] = np.eye(N_p + 1)

    # x_hat(k|k) = Ex x_w + Eh x_hat(k|k-1) + Es s + M v;  delta_hat = -K x_hat(k|k).
    Ex, Eh, Es = M @ zx, np.eye(ni) - M @ Ci, M @ zs
    Bu = Bw[:, [IN_U]]
    Bf = np.zeros((nw, ns))
    Bf[:, :3] = Bw[:, 1:]
    Acl_i = Ai - Bi @ K
    A = np.block([[Aw - Bu @ K @ Ex, -Bu @ K @ Eh], [Acl_i @ Ex, Acl_i @ Eh]])
    B_s = np.vstack([Bf - Bu @ K @ Es, Acl_i @ Es])
    B_w = np.vstack([Bu, np.zeros((ni, 1))])
    B_v = np.vstack([-Bu @ K @ M, Acl_i @ M])
    c_delta = np.zeros(nw + ni)
    c_delta[IDELTA] = 1.0
    return {"A": A, "B_s": B_s, "B_w": B_w, "B_v": B_v, "c_delta": c_delta, "grid": g}


def exogenous_inputs(signals: dict, g: dict) -> np.ndarray:
    """Closed-loop input array ``(N, 3 + N_p + 1)``: ``[f_v, f_v', f_w, ft~(k - d_vi + n)]``."""
    k = np.arange(len(signals["f_t"]))
    cols = [signals["f_v"], signals["f_v_dot"], signals["f_w"]]
    # e_n(j), j = k - d_vi, is 0 before the record (MODEL.md §6): so is its target part.
    seen = k - g["d_vi"] >= 0
    cols += [
        shifted_target(signals["f_t"], g["N_t"], k - g["d_vi"] + p) * seen
        for p in range(g["N_p"] + 1)
    ]
    return np.column_stack(cols)


def delta_sim(
    params: dict,
    vehicle: dict,
    W_t: float,
    W_v: float,
    W_w: float,
    preview: bool,
    signals: dict,
    Ts: float,
) -> np.ndarray:
    """Noise-free closed-loop steering prediction ``delta_sim(k)`` (MODEL.md §8).

    The dense closed loop of ``closed_loop`` simulated by ``scipy.signal.dlsim`` from rest.
    """
    cl = closed_loop(params, vehicle, W_t, W_v, W_w, preview, Ts)
    s = exogenous_inputs(signals, cl["grid"])
    system = (cl["A"], cl["B_s"], cl["c_delta"][None, :], np.zeros((1, s.shape[1])), Ts)
    _, y, _ = sig.dlsim(system, s)
    return y[:, 0]


def simulate_loop(
    params: dict,
    vehicle: dict,
    W_t: float,
    W_v: float,
    W_w: float,
    preview: bool,
    signals: dict,
    Ts: float,
    *,
    process_noise=None,
    measurement_noise=None,
    model=None,
    gain=None,
) -> dict:
    """Per-step Python loop of the closed loop (MODEL.md §6-8), optionally with driver noise.

    ``process_noise`` (N,) is added to u; ``measurement_noise`` (N, N_p + 3) to z (already
    scaled: per-sample values). Returns the world outputs ``y, psi, delta, a_ve, w_ve``
    (N each) and the command ``delta_hat``.
    """
    g = grid(params, W_t, preview, Ts)
    d_vi, d_ve, N_p, N_t = g["d_vi"], g["d_ve"], g["N_p"], g["N_t"]
    U = vehicle["U"]
    if model is None:
        model = internal_model(params, vehicle, W_t, W_v, W_w, preview, Ts)
    A, B, _, C, _, _, _ = model
    K, M = lqg_gains(*model, params["q_delta"]) if gain is None else gain
    Adw, Bdw, Cdw, Ddw = world(vehicle, params, Ts)
    f_t = signals["f_t"]
    N = len(f_t)
    preview_n = np.arange(N_p + 1)

    x = np.zeros(N_WORLD)
    xhat_pred = np.zeros(A.shape[0])
    out = np.zeros((N, len(OUT_NAMES)))
    delta_hat = np.zeros(N)

    def past(k, d, o):  # world output o at step k - d; 0 before the record
        return out[k - d, o] if k - d >= 0 else 0.0

    for k in range(N):
        f = np.array([0.0, signals["f_v"][k], signals["f_v_dot"][k], signals["f_w"][k]])
        out[k] = Cdw @ x + Ddw @ f  # no output depends on u (checked in _internal_continuous)
        z = np.empty(N_p + 3)
        # e_n(j) is a signal like the others: 0 before the record (MODEL.md §6).
        z[: N_p + 1] = (
            shifted_target(f_t, N_t, k - d_vi + preview_n) * (k - d_vi >= 0)
            - past(k, d_vi, OY)
            - preview_n * U * Ts * past(k, d_vi, OPSI)
        )
        z[N_p + 1] = past(k, d_ve, OAVE)
        z[N_p + 2] = past(k, d_ve, OWVE)
        if measurement_noise is not None:
            z = z + measurement_noise[k]
        xhat = xhat_pred + M @ (z - C @ xhat_pred)
        delta_hat[k] = -(K @ xhat)[0]
        xhat_pred = A @ xhat + B[:, 0] * delta_hat[k]
        f[IN_U] = delta_hat[k] + (0.0 if process_noise is None else process_noise[k])
        x = Adw @ x + Bdw @ f
    res = {name: out[:, i] for i, name in enumerate(OUT_NAMES)}
    res["delta_hat"] = delta_hat
    return res


def delta_sim_loop(
    params: dict,
    vehicle: dict,
    W_t: float,
    W_v: float,
    W_w: float,
    preview: bool,
    signals: dict,
    Ts: float,
) -> np.ndarray:
    """``delta_sim`` computed by the per-step loop ``simulate_loop`` (second implementation)."""
    return simulate_loop(params, vehicle, W_t, W_v, W_w, preview, signals, Ts)["delta"]


def noise_rms(
    params: dict, vehicle: dict, W_t: float, W_v: float, W_w: float, preview: bool, Ts: float
) -> float:
    """Stationary RMS of world ``delta`` due to the driver noises ``w, v`` (MODEL.md §10).

    Per-sample covariances ``W^2 T_REF/Ts`` (process noise, added to u) and ``Rn``
    (measurement noise); closed-loop state covariance by a discrete Lyapunov solve.
    """
    model = internal_model(params, vehicle, W_t, W_v, W_w, preview, Ts)
    cl = closed_loop(params, vehicle, W_t, W_v, W_w, preview, Ts, model=model)
    Rn = model[5]
    Bn = np.hstack([cl["B_w"], cl["B_v"]])
    cov = sla.block_diag(np.array([[params["W"] ** 2 * T_REF / Ts]]), Rn)
    X = sla.solve_discrete_lyapunov(cl["A"], Bn @ cov @ Bn.T)
    c = cl["c_delta"]
    return float(np.sqrt(c @ X @ c))


# --------------------------------------------------------------------------- presets

_COMMON_VEHICLE = {"m": 650.0, "l_f": 1.85, "l_r": 1.65, "C_f": 100e3, "C_r": 230e3, "I": 450.0}
VEHICLES = {
    "fast": {**_COMMON_VEHICLE, "G": 150.0, "U": 40.0},
    "slow": {**_COMMON_VEHICLE, "G": 30.0, "U": 10.0},
}


def table5(vehicle_name: str) -> dict:
    """Table 5 parameters (averaged data) resolved for one vehicle (MODEL.md §11)."""
    slow = vehicle_name == "slow"
    return {
        "q_delta": 0.087 if slow else 0.13,
        "V_a": 0.46,
        "V_w": 0.033,
        "V_p": 1.1,
        "W": 0.32,
        "tau_vi": 0.16,
        "tau_ve": 0.19,
        "T_t": -0.55 if slow else 0.0,
        "T_p": 0.85,
        "w_nm": 10.0,
        "z_nm": 0.54,
    }
