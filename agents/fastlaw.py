"""The control law compiled: `agents.law.step` for arrays, bit for bit, with numba.

`agents.law.step` is the specification; `law_step` here mirrors it line by line (the
same sums in the same order, the same operations) on a robot's shared variables laid
out as one float64 row, so that the fast engines step thousands of robots without a
Python object per robot. Integers and booleans are stored as floats (exact below
2**53). Like the law, it is pure: no I/O, no clock, no random draws.

`py_hypot` is CPython's `math.hypot` (its `vector_norm`: exact squares, compensated
sums and one correction step), which the reference uses to clip speeds; C's hypot,
what numba would call otherwise, differs from it in the last bit now and then.
"""

from __future__ import annotations

import math

import numpy as np

from zenform.agents.jit import njit, njit_borrowing
from zenform.agents.law import PUSH_FLOOR, PUSH_STEP_SHARE, ROUNDING_ROOM, LawParams
from zenform.agents.state import STAGE_LINE, STAGE_RECTANGLE, Broadcast, Relay

# Columns of a shared-state row (Broadcast); W1H/W2H hold the relay's hops, or NO_RELAY.
K, PSI, PHI, XI, N, STAGE, CALM, ANCHOR, DESC, ARRIVAL, W1H, W1Q, W1C, W2H, W2Q, W2C = range(16)
NS = 16
NO_RELAY = -1.0

# Entries of the parameter vector read by the kernel.
P_N, P_S1, P_S2, P_T, P_V0, P_VMAX, P_SETTLE_STEPS, P_SETTLE_TOL = range(8)
P_PHI_TOL, P_CROSS_TOL, P_GAIN, P_KEEP_COUNT, P_LANDED_TOL = range(8, 13)
P_ANCHOR_FIRST, P_GAMMA_ACROSS, P_ROW_CHANGE_BOTH = range(13, 16)  # the readings, as 0 / 1
P_KEEP_CONNECTED, P_R, P_LINK_MARGIN, P_CHAIN, P_RELAY_AHEAD, P_FOLD_DIRECT = range(16, 22)
P_PUSH = 22  # agreement == "push"
P_REJOIN = 23  # rejoin (with the direct fold)
P_SHIFT = 24  # every other row's shift along the rows, in s1 (agents.law.site_offset)
NP = 25

_LINE = float(STAGE_LINE)
_RECT = float(STAGE_RECTANGLE)
_SPLIT = 134217729.0  # 2**27 + 1, Veltkamp's constant: splits a double into halves
_DBL_MIN = 2.2250738585072014e-308


def params_vector(p: LawParams) -> np.ndarray:
    """The law's parameters as the float64 vector `law_step` reads."""
    v = np.zeros(NP)
    v[P_N], v[P_S1], v[P_S2], v[P_T], v[P_V0], v[P_VMAX] = p.n, p.s1, p.s2, p.T, p.v0, p.vmax
    v[P_SETTLE_STEPS], v[P_SETTLE_TOL], v[P_PHI_TOL] = p.settle_steps, p.settle_tol, p.phi_tol
    v[P_CROSS_TOL], v[P_GAIN], v[P_KEEP_COUNT] = p.cross_tol, p.gain, float(p.keep_count)
    v[P_LANDED_TOL] = p.landed_tol
    v[P_ANCHOR_FIRST] = p.anchor == "first"
    v[P_GAMMA_ACROSS] = p.gamma == "across"
    v[P_ROW_CHANGE_BOTH] = p.row_change == "both"
    v[P_KEEP_CONNECTED], v[P_R], v[P_LINK_MARGIN] = float(p.keep_connected), p.r, p.link_margin
    v[P_CHAIN] = p.agreement == "chain"
    v[P_PUSH] = p.agreement == "push"
    v[P_RELAY_AHEAD] = float(p.relay_ahead)
    v[P_FOLD_DIRECT] = p.fold == "direct"
    v[P_REJOIN] = p.rejoin and p.fold == "direct"
    v[P_SHIFT] = p.shift
    return v


@njit(cache=True, inline="always")
def _site(N: float, Kb: int, P: np.ndarray) -> tuple[float, float]:
    """agents.law.site_offset: site N from site 1, along and across the rows, m."""
    rows_before = (int(N) - 1) // Kb
    along = ((int(N) - 1) % Kb + P[P_SHIFT] * (rows_before % 2)) * P[P_S1]
    return along, rows_before * P[P_S2]


def pack(b: Broadcast, out: np.ndarray) -> None:
    """Write `b` into the row `out` (NS floats)."""
    out[K], out[PSI], out[PHI], out[XI], out[N] = b.K, b.psi, b.phi, b.xi, b.N
    out[STAGE], out[CALM], out[ANCHOR], out[DESC] = b.stage, b.calm, b.anchor, b.descending
    out[ARRIVAL] = b.arrival
    for relay, h, q, c in ((b.w1, W1H, W1Q, W1C), (b.w2, W2H, W2Q, W2C)):
        if relay is None:
            out[h], out[q], out[c] = NO_RELAY, 0.0, 0.0
        else:
            out[h], out[q], out[c] = relay.hops, relay.dq, relay.dc


def pack_all(shared: list[Broadcast]) -> np.ndarray:
    """Every robot's variables as an (n, NS) array."""
    rows = np.zeros((len(shared), NS))
    for i, b in enumerate(shared):
        pack(b, rows[i])
    return rows


def _relay(hops: float, dq: float, dc: float) -> Relay | None:
    return None if hops < 0 else Relay(dq, dc, int(hops))


def unpack(row: np.ndarray) -> Broadcast:
    """The Broadcast a row holds (the exact inverse of `pack`)."""
    v = row.tolist()
    return Broadcast(
        K=int(v[K]),
        psi=v[PSI],
        phi=v[PHI],
        xi=int(v[XI]),
        N=int(v[N]),
        stage=int(v[STAGE]),
        calm=bool(v[CALM]),
        anchor=bool(v[ANCHOR]),
        descending=bool(v[DESC]),
        arrival=int(v[ARRIVAL]),
        w1=_relay(v[W1H], v[W1Q], v[W1C]),
        w2=_relay(v[W2H], v[W2Q], v[W2C]),
    )


def unpack_all(rows: np.ndarray) -> list[Broadcast]:
    """Every row as a Broadcast."""
    return [unpack(row) for row in rows]


@njit(cache=True, inline="always")
def _two_product(x: float, y: float) -> tuple[float, float]:
    """The product x * y as an exact sum hi + lo (Dekker's, with Veltkamp's split)."""
    hi = x * y
    t = _SPLIT * x
    xh = t - (t - x)
    xl = x - xh
    t = _SPLIT * y
    yh = t - (t - y)
    yl = y - yh
    lo = ((xh * yh - hi) + xh * yl + xl * yh) + xl * yl
    return hi, lo


@njit(cache=True)
def py_hypot(x: float, y: float) -> float:
    """CPython 3.11's math.hypot(x, y) for finite x, y, bit for bit.

    Subnormal inputs (below 2.2e-308) may differ from it in the last place.
    """
    a, b = abs(x), abs(y)
    big = a if a > b else b
    if math.isinf(big) or big == 0.0:
        return big
    _, max_e = math.frexp(big)
    if max_e < -1023:  # ldexp(1, -max_e) would overflow: CPython rescales by DBL_MIN
        return _DBL_MIN * py_hypot(a / _DBL_MIN, b / _DBL_MIN)
    scale = math.ldexp(1.0, -max_e)
    csum, frac1, frac2 = 1.0, 0.0, 0.0
    for v in (a, b):
        v = v * scale
        hi, lo = _two_product(v, v)
        s = csum + hi
        frac2 += (csum - s) + hi
        csum = s
        frac1 += lo
    h = math.sqrt(csum - 1.0 + (frac1 + frac2))
    hi, lo = _two_product(-h, h)
    s = csum + hi
    frac2 += (csum - s) + hi
    csum = s
    frac1 += lo
    v = csum - 1.0 + (frac1 + frac2)
    h += v / (2.0 * h)
    return h / scale


@njit(cache=True, inline="always")
def _line_target(q: float, has_a: bool, qa: float, has_b: bool, qb: float, s1: float) -> float:
    """(12)-(14), as agents.law.line_target."""
    if has_a and has_b:
        return (qa + qb) / 2
    if has_a:
        return (qa + q + s1) / 2
    if has_b:
        return (qb + q - s1) / 2
    return q


@njit(cache=True, inline="always")
def _nearest(
    q_i: float, direction: float, row: float, skip: int, sin_phi: float, cos_phi: float,
    nb: np.ndarray, m: int, xs: np.ndarray, ys: np.ndarray, sh: np.ndarray,
) -> tuple[int, float]:  # fmt: skip
    """agents.law._nearest over the same-row neighbours but `skip`: (index or -1, q)."""
    best, best_q = -1, 0.0
    for j in range(m):
        if j == skip or sh[nb[j], XI] != row:
            continue
        qj = sin_phi * xs[nb[j]] - cos_phi * ys[nb[j]]
        gap = direction * (qj - q_i)
        if gap > 0 and (best < 0 or gap < direction * (best_q - q_i)):
            best, best_q = j, qj
    return best, best_q


@njit(cache=True, inline="always")
def _side(
    is_side: bool, col: int, best: int, best_hops: float, q_i: float, F: float,
    sin_phi: float, cos_phi: float, nb: np.ndarray, xs: np.ndarray, ys: np.ndarray,
    sh: np.ndarray, n: int, out: np.ndarray,
) -> tuple[bool, float, float]:  # fmt: skip
    """agents.law._side_relay from its chosen source (neighbour `best`, fewest hops).

    Writes the relay into out[col:col+3] and returns where the side robot is.
    """
    if is_side:
        out[col], out[col + 1], out[col + 2] = 0.0, 0.0, 0.0
        return True, q_i, F
    if best < 0 or best_hops + 1 > n:
        out[col], out[col + 1], out[col + 2] = NO_RELAY, 0.0, 0.0
        return False, 0.0, 0.0
    p = nb[best]
    x, y = xs[p], ys[p]
    wq = (sin_phi * x - cos_phi * y) + sh[p, col + 1]
    wc = (cos_phi * x + sin_phi * y) + sh[p, col + 2]
    out[col], out[col + 1], out[col + 2] = best_hops + 1, wq - q_i, wc - F
    return True, wq, wc


@njit(cache=True)
def law_step(
    my_id: int, me: np.ndarray, calm_steps: int, x: float, y: float, nb_id: np.ndarray,
    nb_x: np.ndarray, nb_y: np.ndarray, nb_sh: np.ndarray, m: int, P: np.ndarray,
    out: np.ndarray,
) -> tuple[float, float, int]:  # fmt: skip
    """One step of the law for one robot: agents.law.step on rows, bit for bit.

    Args:
        my_id: the robot's id.
        me: its shared row at step k (not written).
        calm_steps: its private calm counter.
        x: its sensed position, m.
        y: its sensed position, m.
        nb_id: the neighbours' ids, ascending (first m valid).
        nb_x: their positions, m.
        nb_y: their positions, m.
        nb_sh: their shared rows, (>= m, NS).
        m: how many neighbours.
        P: `params_vector` of the law.
        out: receives the robot's shared row for step k + 1 (must not be `me`).

    Returns:
        The velocity command (vx, vy), m/s, clipped to vmax, and the next calm counter.
    """
    return law_step_at(
        my_id, me, calm_steps, x, y, np.arange(m), m, nb_id, nb_x, nb_y, nb_sh, P, out
    )


@njit(cache=True)
def law_step_held(
    my_id: int, me: np.ndarray, calm_steps: int, x: float, y: float, nb_id: np.ndarray,
    nb_x: np.ndarray, nb_y: np.ndarray, nb_sh: np.ndarray, m: int, held_id: np.ndarray,
    held_x: np.ndarray, held_y: np.ndarray, held_quiet: np.ndarray, g: int, P: np.ndarray,
    out: np.ndarray,
) -> tuple[float, float, int]:  # fmt: skip
    """`law_step` with g held neighbours (agents.law.step's `held`): ids and positions.

    `held_quiet` is 1.0 for a held neighbour in agents.law.step's `quiet`, else 0.0.
    """
    return law_step_held_at(
        my_id, me, calm_steps, x, y, np.arange(m), m, nb_id, nb_x, nb_y, nb_sh, held_id,
        held_x, held_y, held_quiet, g, P, out,
    )  # fmt: skip


@njit_borrowing(cache=True)
def law_step_at(
    my_id: int, me: np.ndarray, calm_steps: int, x: float, y: float, nb: np.ndarray, m: int,
    ids: np.ndarray, xs: np.ndarray, ys: np.ndarray, sh: np.ndarray, P: np.ndarray,
    out: np.ndarray,
) -> tuple[float, float, int]:  # fmt: skip
    """`law_step` with the neighbours given as indices into arrays of messages.

    Neighbour a of the m is message nb[a]: sender ids[nb[a]], position (xs[nb[a]],
    ys[nb[a]]), variables sh[nb[a]]; ascending by id. No copy is made of them.
    """
    return law_step_held_at(
        my_id, me, calm_steps, x, y, nb, m, ids, xs, ys, sh, ids, xs, ys, xs, 0, P, out
    )


@njit_borrowing(cache=True)
def law_step_held_at(
    my_id: int, me: np.ndarray, calm_steps: int, x: float, y: float, nb: np.ndarray, m: int,
    ids: np.ndarray, xs: np.ndarray, ys: np.ndarray, sh: np.ndarray, held_id: np.ndarray,
    held_x: np.ndarray, held_y: np.ndarray, held_quiet: np.ndarray, g: int, P: np.ndarray,
    out: np.ndarray,
) -> tuple[float, float, int]:  # fmt: skip
    """`law_step_at` with the first g of (held_id, held_x, held_y) held (agents.law.held_share).

    Those with `held_quiet` 1.0 are agents.law.step's `quiet` (`_link_share`).
    """
    n = int(P[P_N])
    s1, T = P[P_S1], P[P_T]
    for c in range(NS):
        out[c] = me[c]
    sin_phi, cos_phi = math.sin(me[PHI]), math.cos(me[PHI])
    q_i = sin_phi * x - cos_phi * y
    F = cos_phi * x + sin_phi * y
    row = me[XI]
    rejoin = P[P_REJOIN] != 0.0
    skip_late = rejoin and me[STAGE] == _RECT  # agents.law: latecomers are no row-mates

    # One pass over the neighbours, in id order: (4)-(6) over all of them, (7)-(11) over
    # the same row, the relays' sources, and what the line detector asks of them.
    k_sum, psi_sum, counted = 0, 0.0, 0
    rect_k, rect_psi, rect_phi, rect_n = 0, 0.0, 0.0, 0  # the robots of stage two (rejoin)
    rect_low = -1  # of them, the lowest N (ties: low id): agents.law.lattice_origin
    yields = False  # a robot of stage two with a lower id holds this robot's ID (rejoin)
    phi_sum, n_same, c_sum, n_on = 0.0, 0, 0.0, 0
    phi_min = me[PHI]
    alpha, alpha_q, beta, beta_q = -1, 0.0, -1, 0.0
    b1, b1_hops, b2, b2_hops = -1, 0.0, -1, 0.0  # fewest hops from z_1, z_K̄ (ties: low id)
    quiet, any_rect = True, False
    for j in range(m):
        p = nb[j]
        h = sh[p, W1H]  # the relays' sources: every robot heard, latecomers too
        if h >= 0 and (b1 < 0 or h < b1_hops or (h == b1_hops and ids[p] < ids[nb[b1]])):
            b1, b1_hops = j, h
        h = sh[p, W2H]
        if h >= 0 and (b2 < 0 or h < b2_hops or (h == b2_hops and ids[p] < ids[nb[b2]])):
            b2, b2_hops = j, h
        if skip_late and sh[p, STAGE] == _LINE and sh[p, N] == 0.0:
            continue
        counted += 1
        k_sum += int(sh[p, K])
        psi_sum += sh[p, PSI]
        if sh[p, STAGE] == _RECT:
            if rejoin and me[N] > 0 and sh[p, N] == me[N] and (
                ids[p] < my_id or me[STAGE] == _LINE
            ):
                yields = True
            rect_k += int(sh[p, K])
            rect_psi += sh[p, PSI]
            if rect_n == 0 or sh[p, PHI] < rect_phi:
                rect_phi = sh[p, PHI]
            rect_n += 1
            if rect_low < 0 or sh[p, N] < sh[rect_low, N]:
                rect_low = p
        stage = sh[p, STAGE]
        any_rect = any_rect or stage == _RECT
        if sh[p, XI] != row:
            continue
        if stage == _LINE and not (
            sh[p, CALM] != 0.0 and sh[p, K] == me[K] and abs(sh[p, PHI] - me[PHI]) < P[P_PHI_TOL]
        ):
            quiet = False
        n_same += 1
        phi_sum += sh[p, PHI]
        if sh[p, PHI] < phi_min:
            phi_min = sh[p, PHI]
        qj = sin_phi * xs[p] - cos_phi * ys[p]
        if sh[p, DESC] == 0.0:
            c_sum += cos_phi * xs[p] + sin_phi * ys[p]
            n_on += 1
        if qj < q_i and (alpha < 0 or qj > alpha_q):
            alpha, alpha_q = j, qj
        elif qj > q_i and (beta < 0 or qj < beta_q):
            beta, beta_q = j, qj
    everyone = 1 + counted
    out[K] = (int(me[K]) + k_sum) // everyone
    out[PSI] = (me[PSI] + psi_sum) / everyone
    out[PHI] = (me[PHI] + phi_sum) / (1 + n_same)
    M = (F + c_sum) / (1 + n_on)
    Q = _line_target(q_i, alpha >= 0, alpha_q, beta >= 0, beta_q, s1)
    if P[P_CHAIN] != 0.0:
        out[PHI] = phi_min
        if me[STAGE] == _LINE and alpha >= 0:
            Q = alpha_q + s1
    elif P[P_PUSH] != 0.0:
        out[PHI] = phi_min
        flat = abs(M - F) < P[P_SETTLE_TOL]
        if me[STAGE] == _LINE and flat and alpha >= 0 and beta >= 0:
            Q = max(alpha_q + s1, beta_q - s1)
        elif me[STAGE] == _LINE and flat and alpha >= 0:
            Q = max(Q, alpha_q + s1)

    my_N = me[N]
    has_w1, w1q, w1c = _side(
        my_N == 1 and row == 1, W1H, b1, b1_hops, q_i, F, sin_phi, cos_phi, nb, xs, ys, sh,
        n, out,
    )  # fmt: skip
    has_w2, w2q, w2c = _side(
        my_N == me[K] and my_N > 0 and row == 1, W2H, b2, b2_hops, q_i, F, sin_phi, cos_phi,
        nb, xs, ys, sh, n, out,
    )  # fmt: skip

    late = rejoin and me[STAGE] == _LINE and my_N == 0 and rect_n > 0
    if yields:
        Q_hat, M_hat = q_i, F
        out[N], out[STAGE], out[XI], out[CALM] = 0.0, _LINE, 1.0, 0.0
        out[ANCHOR], out[DESC], out[ARRIVAL] = 0.0, 0.0, 0.0
        calm_next = 0
    elif late:
        out[K] = rect_k // rect_n
        out[PSI] = rect_psi / rect_n
        out[PHI] = rect_phi
        site_w1, site_q, site_c, last = has_w1, w1q, w1c, n
        if not has_w1:  # agents.law.lattice_origin: site 1 from a robot of stage two, alone
            low_N, Kb = int(sh[rect_low, N]), int(me[K])
            site_w1, last = True, 1
            low_q, low_c = _site(low_N, Kb, P)
            site_q = sin_phi * xs[rect_low] - cos_phi * ys[rect_low] - low_q
            site_c = cos_phi * xs[rect_low] + sin_phi * ys[rect_low] - low_c
        Q_hat, M_hat = _rejoin(my_id, me, q_i, F, site_w1, site_q, site_c, sin_phi, cos_phi,
                               nb, m, ids, xs, ys, sh, last, P, out)  # fmt: skip
        calm_next = 0
    elif me[STAGE] == _RECT and P[P_FOLD_DIRECT] != 0.0 and (row >= 2 or rejoin):
        Q_hat, M_hat = q_i, F  # agents.law.slot_target
        if row == 1 and my_N == 1:
            M_hat = M
        elif has_w1:
            dq, dc = _site(my_N, int(me[K]), P)
            Q_hat, M_hat = w1q + dq, w1c + dc
        calm_next = calm_steps
    elif me[STAGE] == _RECT and row >= 2:
        Q_hat, M_hat = _lower_row(
            my_id, me, q_i, F, M, sin_phi, cos_phi, nb, m, ids, xs, ys, sh,
            has_w1, w1q, has_w2, w2q, w2c, P, out,
        )  # fmt: skip
        calm_next = calm_steps
    else:
        Q_hat, M_hat = Q, M
        tol = P[P_SETTLE_TOL]
        calm = abs(Q - q_i) < tol and abs(M - F) < tol
        out[CALM] = 1.0 if calm else 0.0
        calm_next = calm_steps
        if me[STAGE] == _LINE:
            left_silent = (
                rejoin and g > 0 and alpha < 0
                and _cut_off_left(nb, m, ids, held_id, held_x, held_y, g, sin_phi, cos_phi, q_i)
            )  # fmt: skip
            calm_next = _count_and_start(
                me, calm_steps, calm and quiet, alpha, beta, any_rect, rejoin and g > 0,
                left_silent, nb, sh, n, P, out,
            )  # fmt: skip
            if (  # agents.law: where N was put, asked of a robot cut off (agents.law.cut_off)
                rejoin and g > 0 and out[STAGE] == _RECT and has_w1
                and _cut_off(nb, m, ids, held_id, g)
            ):  # fmt: skip
                column = q_i - (w1q + (out[N] - 1) * s1)
                if not (abs(column) < s1 / 2 and abs(F - w1c) < P[P_S2] / 2):
                    out[N], out[STAGE], out[XI] = 0.0, _LINE, 1.0

    gain = P[P_GAIN]
    v_bar = gain * (Q_hat - q_i) / T
    v_hat = gain * (M_hat - F) / T
    if P[P_PUSH] != 0.0 and me[STAGE] == _LINE and m > 0:
        gap2 = math.inf
        for j in range(m):
            dx, dy = xs[nb[j]] - x, ys[nb[j]] - y
            d2 = dx * dx + dy * dy
            if d2 < gap2:
                gap2 = d2
        cap = max(PUSH_STEP_SHARE * math.sqrt(gap2) / T, PUSH_FLOOR * P[P_VMAX])
        speed = py_hypot(v_bar, v_hat)
        if speed > cap:
            v_bar, v_hat = v_bar * cap / speed, v_hat * cap / speed
    v0, psi = P[P_V0], me[PSI]
    vx = v_bar * sin_phi + v_hat * cos_phi + v0 * math.cos(psi)
    vy = -v_bar * cos_phi + v_hat * sin_phi + v0 * math.sin(psi)
    vmax = P[P_VMAX]
    speed = py_hypot(vx, vy)
    if speed > vmax:
        vx, vy = vx * vmax / speed, vy * vmax / speed
    if P[P_KEEP_CONNECTED] != 0.0:
        radius = P[P_R] / 2 * (1.0 - ROUNDING_ROOM) - P[P_LINK_MARGIN]
        margin, r = P[P_LINK_MARGIN], P[P_R]
        dx, dy = vx * T, vy * T
        share, tx, ty, tid = _link_share(
            x, y, dx, dy, nb, m, ids, xs, ys, radius, margin, held_id, held_quiet, g
        )
        if g > 0:
            hs, hx, hy, hid = _held_share(x, y, dx, dy, held_id, held_x, held_y, g, radius, r)
            if hs < share or (hs == share and hid >= 0 and tid >= 0 and hid < tid):
                share, tx, ty, tid = hs, hx, hy, hid
        if tid < 0:
            vx, vy = share * vx, share * vy
        else:  # agents.law.slide_onto the tightest link, then every link's share
            dx, dy = _slide_onto(x, y, dx, dy, tx, ty, radius)
            share = _link_share(
                x, y, dx, dy, nb, m, ids, xs, ys, radius, margin, held_id, held_quiet, g
            )[0]
            if g > 0:
                hs = _held_share(x, y, dx, dy, held_id, held_x, held_y, g, radius, r)[0]
                share = min(share, hs)
            vx, vy = share * (dx / T), share * (dy / T)
    if P[P_RELAY_AHEAD] != 0.0:
        dx, dy = (vx - v0 * math.cos(psi)) * T, (vy - v0 * math.sin(psi)) * T
        for h in (W1H, W2H):
            if out[h] > 0.0:  # agents.law.relay_from: a source's own offset stays 0
                out[h + 1] = out[h + 1] - (sin_phi * dx - cos_phi * dy)
                out[h + 2] = out[h + 2] - (cos_phi * dx + sin_phi * dy)
    return vx, vy, calm_next


@njit_borrowing(cache=True)
def _link_share(
    x: float, y: float, dx: float, dy: float, nb: np.ndarray, m: int, ids: np.ndarray,
    xs: np.ndarray, ys: np.ndarray, radius: float, margin: float, held_id: np.ndarray,
    held_quiet: np.ndarray, g: int,
) -> tuple[float, float, float, int]:  # fmt: skip
    """agents.law._tightest_link over the Gabriel links (agents.law.gabriel_links).

    Returns the share and the tightest kept link's position and id (-1 at share 1).
    A link's bound is computed first and the link tested for a witness only if that
    bound would lower the share (or tie it with a lower id): the share is a minimum, so
    skipping links that cannot lower it gives the same value, and the O(m) witness test
    runs for a few links, not m.
    With `margin` > 0 a witness lies that far inside the circle (gabriel_links's). One
    of the first g of `held_id` with `held_quiet` 1.0 (gabriel_links's `quiet`)
    witnesses only a link to another such one.
    """
    share, tx, ty, tid = 1.0, 0.0, 0.0, -1
    a = dx * dx + dy * dy
    if a == 0.0:
        return share, tx, ty, tid
    for j in range(m):
        jx, jy = xs[nb[j]], ys[nb[j]]
        wx, wy = x - (x + jx) / 2, y - (y + jy) / 2
        w2 = wx * wx + wy * wy
        rho2 = max(radius * radius, w2)
        ex, ey = wx + dx, wy + dy
        if ex * ex + ey * ey <= rho2:
            continue
        b = wx * dx + wy * dy
        bound = max(0.0, (-b + math.sqrt(max(0.0, b * b - a * (w2 - rho2)))) / a)
        jid = ids[nb[j]]
        if not (bound < share or (bound == share and tid >= 0 and jid < tid)):
            continue
        witnessed = False
        j_quiet = _is_quiet(jid, held_id, held_quiet, g)
        if margin > 0.0:
            half = 0.5 * math.sqrt((x - jx) * (x - jx) + (y - jy) * (y - jy)) - margin
            mx, my = (x + jx) / 2, (y + jy) / 2
            for k in range(m):
                if half <= 0.0:
                    break
                kx, ky = xs[nb[k]], ys[nb[k]]
                if k != j and (kx - mx) * (kx - mx) + (ky - my) * (ky - my) < half * half and (
                    j_quiet or not _is_quiet(ids[nb[k]], held_id, held_quiet, g)
                ):
                    witnessed = True
                    break
        else:
            for k in range(m):
                kx, ky = xs[nb[k]], ys[nb[k]]
                if k != j and (x - kx) * (jx - kx) + (y - ky) * (jy - ky) < 0.0 and (
                    j_quiet or not _is_quiet(ids[nb[k]], held_id, held_quiet, g)
                ):
                    witnessed = True
                    break
        if not witnessed:
            share, tx, ty, tid = bound, jx, jy, jid
    return share, tx, ty, tid


@njit_borrowing(cache=True)
def _is_quiet(robot: int, held_id: np.ndarray, held_quiet: np.ndarray, g: int) -> bool:
    """Whether `robot` is among the first g of `held_id` with `held_quiet` 1.0."""
    for h in range(g):
        if held_id[h] == robot:
            return held_quiet[h] != 0.0
    return False


@njit(cache=True, inline="always")
def _disk_share(
    x: float, y: float, dx: float, dy: float, jx: float, jy: float, radius: float, a: float
) -> float:
    """agents.law._disk_share: the share of the step the link to (jx, jy) allows."""
    wx, wy = x - (x + jx) / 2, y - (y + jy) / 2
    w2 = wx * wx + wy * wy
    rho2 = max(radius * radius, w2)
    ex, ey = wx + dx, wy + dy
    if ex * ex + ey * ey <= rho2:
        return 1.0
    b = wx * dx + wy * dy
    return max(0.0, (-b + math.sqrt(max(0.0, b * b - a * (w2 - rho2)))) / a)


@njit_borrowing(cache=True)
def _cut_off(nb: np.ndarray, m: int, ids: np.ndarray, held_id: np.ndarray, g: int) -> bool:
    """agents.law.cut_off: one of the g held robots is not among the m heard."""
    for h in range(g):
        heard = False
        for j in range(m):
            if ids[nb[j]] == held_id[h]:
                heard = True
                break
        if not heard:
            return True
    return False


@njit_borrowing(cache=True)
def _cut_off_left(
    nb: np.ndarray, m: int, ids: np.ndarray, held_id: np.ndarray, held_x: np.ndarray,
    held_y: np.ndarray, g: int, sin_phi: float, cos_phi: float, q_i: float,
) -> bool:  # fmt: skip
    """agents.law.cut_off_left: a held robot not among the m heard was last left of q_i."""
    for h in range(g):
        if not sin_phi * held_x[h] - cos_phi * held_y[h] < q_i:
            continue
        heard = False
        for j in range(m):
            if ids[nb[j]] == held_id[h]:
                heard = True
                break
        if not heard:
            return True
    return False


@njit_borrowing(cache=True)
def _held_share(
    x: float, y: float, dx: float, dy: float, gid: np.ndarray, gx: np.ndarray, gy: np.ndarray,
    g: int, radius: float, r: float,
) -> tuple[float, float, float, int]:  # fmt: skip
    """agents.law._tightest_held: only held robots witness held links.

    Returns the share and the tightest held link's position and id (-1 at share 1).
    """
    share, tx, ty, tid = 1.0, 0.0, 0.0, -1
    a = dx * dx + dy * dy
    if a == 0.0:
        return share, tx, ty, tid
    for j in range(g):
        jx, jy = gx[j], gy[j]
        if (jx - x) * (jx - x) + (jy - y) * (jy - y) > r * r:
            continue
        bound = _disk_share(x, y, dx, dy, jx, jy, radius, a)
        jid = gid[j]
        if not (bound < share or (bound == share and tid >= 0 and jid < tid)):
            continue
        witnessed = False
        for k in range(g):
            if gid[k] != gid[j] and (x - gx[k]) * (jx - gx[k]) + (y - gy[k]) * (jy - gy[k]) < 0.0:
                witnessed = True
                break
        if not witnessed:
            share, tx, ty, tid = bound, jx, jy, jid
    return share, tx, ty, tid


@njit(cache=True, inline="always")
def _slide_onto(
    x: float, y: float, dx: float, dy: float, jx: float, jy: float, radius: float
) -> tuple[float, float]:
    """agents.law.slide_onto: the step's end point onto the link's disk."""
    mx, my = (x + jx) / 2, (y + jy) / 2
    wx, wy = x - mx, y - my
    rho2 = max(radius * radius, wx * wx + wy * wy)
    ex, ey = wx + dx, wy + dy
    e2 = ex * ex + ey * ey
    if e2 <= rho2:
        return dx, dy
    f = math.sqrt(rho2) / math.sqrt(e2)
    return ex * f - wx, ey * f - wy


@njit_borrowing(cache=True)
def _rejoin(
    my_id: int, me: np.ndarray, q_i: float, F: float, has_w1: bool, w1q: float, w1c: float,
    sin_phi: float, cos_phi: float, nb: np.ndarray, m: int, ids: np.ndarray, xs: np.ndarray,
    ys: np.ndarray, sh: np.ndarray, last: int, P: np.ndarray, out: np.ndarray,
) -> tuple[float, float]:  # fmt: skip
    """agents.law._rejoin (and vacant_site): a latecomer's Q̂, M̂ and its claim of an ID.

    The sites sought are 1 to `last` (vacant_site's `last`: n, or 1 with no relay of z_1).
    """
    out[CALM] = 0.0
    Kb = int(me[K])
    if not (out[K] == me[K] and abs(out[PHI] - me[PHI]) < P[P_PHI_TOL] and has_w1):
        return q_i, F
    s1, s2 = P[P_S1], P[P_S2]
    best, best_d2, best_q, best_c = -1, 0.0, 0.0, 0.0
    for cand in range(1, last + 1):
        free = True
        for j in range(m):
            if sh[nb[j], N] == cand:
                free = False
                break
        if not free:
            continue
        dq, dc = _site(cand, Kb, P)
        sq, sc = w1q + dq, w1c + dc
        for j in range(m):
            if sh[nb[j], STAGE] == _LINE and sh[nb[j], N] == 0.0 and ids[nb[j]] > my_id:
                continue  # a latecomer of higher id yields the cell
            oq = sin_phi * xs[nb[j]] - cos_phi * ys[nb[j]]
            oc = cos_phi * xs[nb[j]] + sin_phi * ys[nb[j]]
            if abs(oq - sq) < s1 / 2 and abs(oc - sc) < s2 / 2:
                free = False
                break
        if not free:
            continue
        d2 = (sq - q_i) * (sq - q_i) + (sc - F) * (sc - F)
        if best < 0 or d2 < best_d2:
            best, best_d2, best_q, best_c = cand, d2, sq, sc
    if best < 0:
        return q_i, F
    if abs(best_q - q_i) < s1 / 2 and abs(best_c - F) < s2 / 2:
        out[N], out[STAGE] = float(best), _RECT
        out[XI] = float((best - 1) // Kb + 1)
    return best_q, best_c


@njit_borrowing(cache=True)
def _count_and_start(
    me: np.ndarray, calm_steps: int, calm_and_quiet: bool, alpha: int, beta: int,
    any_rect: bool, holding: bool, left_silent: bool, nb: np.ndarray, sh: np.ndarray, n: int,
    P: np.ndarray, out: np.ndarray,
) -> int:  # fmt: skip
    """agents.law._count_and_start: the line detector, the count, the start of stage two.

    `calm_and_quiet`: the robot and every line neighbour of its row were calm and agreed
    on K and phi; `any_rect`: a neighbour is in stage two; `holding`: rejoin, and a
    silent neighbour held (a robot that holds an ID and has no alpha keeps it);
    `left_silent`: agents.law.cut_off_left (one without an ID does not take N = 1).
    """
    calm_next = calm_steps + 1 if calm_and_quiet else 0
    my_N = me[N] if P[P_KEEP_COUNT] != 0.0 else 0.0
    if calm_next >= P[P_SETTLE_STEPS]:
        if alpha < 0 and ((holding and me[N] > 0) or left_silent):
            my_N = me[N]
        elif alpha < 0:
            my_N = 1.0
        elif sh[nb[alpha], N] > 0:
            my_N = sh[nb[alpha], N] + 1
    starts = my_N == n and beta < 0
    joins = me[N] > 0 and any_rect
    if joins:
        my_N = me[N]
    out[N] = my_N
    if my_N > 0 and (starts or joins) and P[P_FOLD_DIRECT] != 0.0:
        out[STAGE] = _RECT
        out[XI] = float((int(my_N) - 1) // int(me[K]) + 1)  # agents.law.slot_row
    elif my_N > 0 and (starts or joins):
        lower = my_N > me[K]
        out[STAGE] = _RECT
        out[XI] = 2.0 if lower else 1.0
        leads = lower and my_N == n
        out[ANCHOR] = 1.0 if leads else 0.0
        out[ARRIVAL] = 1.0 if leads else 0.0
    return calm_next


@njit(cache=True, inline="always")
def _before(arrival_a: float, id_a: int, arrival_b: float, id_b: int) -> bool:
    """(arrival_a, id_a) < (arrival_b, id_b), as Python compares the tuples."""
    return arrival_a < arrival_b or (arrival_a == arrival_b and id_a < id_b)


@njit_borrowing(cache=True)
def _lower_row(
    my_id: int, me: np.ndarray, q_i: float, F: float, M: float, sin_phi: float,
    cos_phi: float, nb: np.ndarray, m: int, ids: np.ndarray, xs: np.ndarray, ys: np.ndarray,
    sh: np.ndarray, has_w1: bool, w1q: float, has_w2: bool, w2q: float, w2c: float, P: np.ndarray,
    out: np.ndarray,
) -> tuple[float, float]:  # fmt: skip
    """agents.law._lower_row: Q̂ and M̂ of a robot in row xi >= 2, and its row change."""
    row = me[XI]
    s2 = P[P_S2]
    even = row % 2 == 0
    down = -1.0 if even else 1.0
    has_up, up_q = (has_w2, w2q) if even else (has_w1, w1q)
    has_down, down_q = (has_w1, w1q) if even else (has_w2, w2q)
    first = P[P_ANCHOR_FIRST] != 0.0
    lead, lead_arrival, lead_q = -1, 0.0, 0.0  # the row's lead anchor among the neighbours
    for j in range(m):
        if sh[nb[j], XI] != row or sh[nb[j], ANCHOR] == 0.0:
            continue
        a = sh[nb[j], ARRIVAL]
        if lead < 0 or (
            _before(a, ids[nb[j]], lead_arrival, ids[nb[lead]])
            if first
            else _before(lead_arrival, ids[nb[lead]], a, ids[nb[j]])
        ):
            lead, lead_arrival = j, a
            lead_q = sin_phi * xs[nb[j]] - cos_phi * ys[nb[j]]
    outranked = lead >= 0 and (
        _before(lead_arrival, ids[nb[lead]], me[ARRIVAL], my_id)
        if first
        else _before(me[ARRIVAL], my_id, lead_arrival, ids[nb[lead]])
    )

    if me[ANCHOR] != 0.0 and not outranked:
        ahead, ahead_q = _nearest(q_i, down, row, -1, sin_phi, cos_phi, nb, m, xs, ys, sh)
        if not has_up:
            Q_hat = q_i
        elif ahead >= 0 and down * (ahead_q - up_q) < 0:
            Q_hat = (q_i + ahead_q) / 2
        else:
            Q_hat = (q_i + up_q) / 2
        across = P[P_GAMMA_ACROSS] != 0.0
        gamma, gamma_dq, gamma_c = -1, 0.0, 0.0
        for j in range(m):
            if sh[nb[j], XI] != row - 1:
                continue
            c = cos_phi * xs[nb[j]] + sin_phi * ys[nb[j]]
            if across:
                dq = abs(c - F)
            else:
                dq = abs((sin_phi * xs[nb[j]] - cos_phi * ys[nb[j]]) - q_i)
            if gamma < 0 or dq < gamma_dq or (dq == gamma_dq and c < gamma_c):
                gamma, gamma_dq, gamma_c = j, dq, c
        if gamma >= 0:
            M_hat = (gamma_c + F - s2) / 2
        elif row == 2 and has_w2:
            M_hat = (w2c + F - s2) / 2
        else:
            M_hat = M
        landed = abs(M_hat - F) <= P[P_LANDED_TOL] / 2
        out[DESC] = 1.0 if (me[DESC] != 0.0 and not landed) else 0.0
        return Q_hat, M_hat

    ahead, ahead_q = _nearest(q_i, down, row, lead, sin_phi, cos_phi, nb, m, xs, ys, sh)
    behind, q_behind = _nearest(q_i, -down, row, lead, sin_phi, cos_phi, nb, m, xs, ys, sh)
    has_behind = behind >= 0
    if not has_behind and lead >= 0:
        has_behind, q_behind = True, lead_q
        if has_up and down * (lead_q - up_q) > 0:
            q_behind = up_q
    if even:
        Q = _line_target(q_i, ahead >= 0, ahead_q, has_behind, q_behind, P[P_S1])
    else:
        Q = _line_target(q_i, has_behind, q_behind, ahead >= 0, ahead_q, P[P_S1])
    passes_down = has_down and down * (Q - down_q) > P[P_CROSS_TOL]
    passes_up = P[P_ROW_CHANGE_BOTH] != 0.0 and has_up and down * (up_q - Q) > P[P_CROSS_TOL]
    if P[P_CHAIN] != 0.0 and has_behind:
        Q = q_behind + down * P[P_S1]
    if passes_down or passes_up:
        below = 0.0
        for j in range(m):
            if sh[nb[j], XI] == row + 1 and sh[nb[j], ARRIVAL] > below:
                below = sh[nb[j], ARRIVAL]
        out[XI], out[ANCHOR], out[DESC], out[ARRIVAL] = row + 1, 1.0, 1.0, 1 + below
        return q_i, F - s2
    out[ANCHOR], out[DESC] = 0.0, 0.0
    return Q, M
