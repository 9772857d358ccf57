"""Float64 brute-force oracle for the res_core operator core.

Deliberately independent of the library: plain Python loops over states,
agents, actions and joint actions, scalar ``math`` arithmetic in float64, no
vectorised tricks and in particular *not* the "greedy hidden layer + delta"
factorisation the kernels use -- every joint action's Q_tot is evaluated from
its full utility vector.

Inputs are numpy arrays (float64 for values, bool for masks, int for action
indices); the tests convert torch tensors with ``to_np`` below.  Mixing weights
are passed as a 4-tuple ``(w1, b1, w2, b2)`` of numpy arrays with shapes
``(..., n, E)``, ``(..., E)``, ``(..., E)``, ``(...)``.

Besides values, the target oracles return a per-state *tolerance* that accounts
for the conditioning of the softmax (see ``_softmax_with_cond``): for large
``beta`` the result is a discontinuous-looking function of the logits, and a
float32 (or float64) implementation whose logits are off by a few ulps can
legitimately move the weights.  The tolerance is a rigorous first-order bound
on that effect, computed from the oracle's own weights; it is negligible unless
beta times the logits' rounding error is large *and* the softmax is not
saturated.
"""

from __future__ import annotations

import itertools
import math

import numpy as np

# --------------------------------------------------------------------------
# scalar building blocks
# --------------------------------------------------------------------------


def elu(x: float) -> float:
    return x if x > 0.0 else math.expm1(x)


def qmix_q_tot(u, w1, b1, w2, b2) -> float:
    """Q_tot of one utility vector ``u`` (list of n floats) for one state.

    ``w1`` is a nested list (n, E), ``b1`` and ``w2`` lists (E,), ``b2`` float.
    """
    n = len(u)
    E = len(b1)
    total = 0.0
    for e in range(E):
        h = b1[e]
        for a in range(n):
            h += u[a] * w1[a][e]
        total += elu(h) * w2[e]
    return total + b2


def vdn_q_tot(u) -> float:
    total = 0.0
    for x in u:
        total += x
    return total


def qmix_scale(q, w1, b1, w2, b2) -> float:
    """Magnitude of all intermediate terms of any Q_tot evaluation in a state.

    ``q`` is the (n, K) nested list of utilities.  Used to bound the rounding
    error of an implementation's Q_tot: |error| <~ c * eps * scale.
    """
    n = len(q)
    E = len(b1)
    s = abs(b2)
    for e in range(E):
        h = abs(b1[e])
        for a in range(n):
            h += max(abs(x) for x in q[a]) * abs(w1[a][e])
        s += h * abs(w2[e])
    return s


def vdn_scale(q) -> float:
    return sum(max(abs(x) for x in row) for row in q)


def _softmax_with_cond(logits, values, beta, logit_err, value_err):
    """Softmax-weighted value of lists ``logits``/``values`` (already masked).

    Returns (value, tolerance) where tolerance bounds how far an
    implementation whose logits are each off by at most ``logit_err`` and
    values by at most ``value_err`` can land from the exact result:
      |sum w'_i v'_i - sum w_i v_i| <= value_err
           + min(max_i |v_i - ref|, (exp(2 beta logit_err) - 1) sum_i w_i |v_i - ref|)
    since w'_i / w_i lies in [exp(-2 beta d), exp(2 beta d)].
    """
    m = len(logits)
    assert m > 0 and m == len(values)
    z = [beta * x for x in logits]
    zmax = max(z)
    w = [math.exp(zi - zmax) for zi in z]
    den = math.fsum(w)
    ref = math.fsum(wi * vi for wi, vi in zip(w, values)) / den
    spread = max(abs(v - ref) for v in values)
    dispersion = math.fsum(wi * abs(v - ref) for wi, v in zip(w, values)) / den
    x = 2.0 * beta * logit_err
    factor = math.expm1(x) if x < 700.0 else math.inf
    cond = min(spread, factor * dispersion) if factor < math.inf else spread
    return ref, value_err + cond


def softmax_value_scalar(logits, values, beta, mask=None) -> float:
    idx = [i for i in range(len(logits)) if mask is None or mask[i]]
    z = [beta * logits[i] for i in idx]
    zmax = max(z)
    w = [math.exp(zi - zmax) for zi in z]
    den = math.fsum(w)
    return math.fsum(wi * values[i] for wi, i in zip(w, idx)) / den


# --------------------------------------------------------------------------
# batched oracles (loops over np.ndindex of the leading shape)
# --------------------------------------------------------------------------


def _lead(arr, trailing):
    return arr.shape[: arr.ndim - trailing]


def greedy_actions(q, avail=None):
    """Per-agent argmax over available actions, ties -> lowest index."""
    lead = _lead(q, 2)
    n, K = q.shape[-2:]
    out = np.zeros(lead + (n,), dtype=np.int64)
    for idx in np.ndindex(*lead):
        for a in range(n):
            best = -1
            best_q = None
            for k in range(K):
                if avail is not None and not avail[idx + (a, k)]:
                    continue
                v = float(q[idx + (a, k)])
                if best < 0 or v > best_q:
                    best, best_q = k, v
            out[idx + (a,)] = best
    return out


def subspace_utilities(q, greedy):
    lead = _lead(q, 2)
    n, K = q.shape[-2:]
    out = np.zeros(lead + (n, K, n), dtype=q.dtype)
    for idx in np.ndindex(*lead):
        for a in range(n):
            for k in range(K):
                for b in range(n):
                    act = k if b == a else int(greedy[idx + (b,)])
                    out[idx + (a, k, b)] = q[idx + (b, act)]
    return out


def subspace_mask(greedy, K, avail=None, dedup=False):
    lead = _lead(greedy, 1)
    n = greedy.shape[-1]
    out = np.zeros(lead + (n, K), dtype=bool)
    for idx in np.ndindex(*lead):
        for a in range(n):
            for k in range(K):
                ok = True if avail is None else bool(avail[idx + (a, k)])
                if dedup and a > 0 and k == int(greedy[idx + (a,)]):
                    ok = False
                out[idx + (a, k)] = ok
    return out


def softmax_value(logits, values, beta, mask=None):
    lead = _lead(logits, 1)
    out = np.zeros(lead, dtype=np.float64)
    for idx in np.ndindex(*lead):
        lg = [float(x) for x in logits[idx]]
        vs = [float(x) for x in values[idx]]
        mk = None if mask is None else [bool(x) for x in mask[idx]]
        out[idx] = softmax_value_scalar(lg, vs, beta, mk)
    return out


def _state_mix(mix, idx):
    w1, b1, w2, b2 = mix
    return (w1[idx].tolist(), b1[idx].tolist(), w2[idx].tolist(), float(b2[idx]))


def _subspace_joint_actions(g, K, avail_rows, dedup):
    """List of joint actions (tuples) of the greedy subspace, with multiplicity."""
    n = len(g)
    acts = []
    for a in range(n):
        for k in range(K):
            if avail_rows is not None and not avail_rows[a][k]:
                continue
            if dedup and a > 0 and k == g[a]:
                continue
            u = list(g)
            u[a] = k
            acts.append(tuple(u))
    return acts


def _target(q, tq, qtot_cur, qtot_tgt, scale_cur, scale_tgt, beta, avail, dedup,
            eps, full=False):
    lead = _lead(q, 2)
    n, K = q.shape[-2:]
    vals = np.zeros(lead, dtype=np.float64)
    tols = np.zeros(lead, dtype=np.float64)
    greedy = greedy_actions(q, avail)
    for idx in np.ndindex(*lead):
        qs = q[idx].tolist()
        tqs = tq[idx].tolist()
        if full:
            acts = list(itertools.product(range(K), repeat=n))
        else:
            g = [int(x) for x in greedy[idx]]
            av = None if avail is None else avail[idx].tolist()
            acts = _subspace_joint_actions(g, K, av, dedup)
        logits = []
        values = []
        for u in acts:
            logits.append(qtot_cur(idx, [qs[b][u[b]] for b in range(n)]))
            values.append(qtot_tgt(idx, [tqs[b][u[b]] for b in range(n)]))
        d_logit = eps * scale_cur(idx, qs)
        # value error: Q_tot rounding plus the rounding of the weighted sum
        # over len(acts) entries (and of the exps / the division)
        d_value = eps * scale_tgt(idx, tqs)
        d_value += eps * (len(acts) + 8) * max(abs(x) for x in values)
        v, tol = _softmax_with_cond(logits, values, beta, d_logit, d_value)
        vals[idx] = v
        tols[idx] = tol
    return vals, greedy, tols


def qmix_subspace_target(q, tq, mix, tmix, beta, avail=None, dedup=False, eps=0.0,
                         full=False):
    """Returns (values, greedy, tolerance_extra) with tolerance_extra the
    conditioning allowance for an implementation with rounding unit ``eps``."""
    E = mix[0].shape[-1]

    def cur(idx, u):
        return qmix_q_tot(u, *_state_mix(mix, idx))

    def tgt(idx, u):
        return qmix_q_tot(u, *_state_mix(tmix, idx))

    n = q.shape[-2]

    # rounding-error model: |err| <= (n + E + 8) * eps * (sum of |terms|)
    def s_cur(idx, qs):
        return (n + E + 8) * qmix_scale(qs, *_state_mix(mix, idx))

    def s_tgt(idx, qs):
        return (n + E + 8) * qmix_scale(qs, *_state_mix(tmix, idx))

    return _target(q, tq, cur, tgt, s_cur, s_tgt, beta, avail, dedup, eps, full)


def full_space_target(q, tq, mix, tmix, beta, eps=0.0):
    vals, _, tols = qmix_subspace_target(q, tq, mix, tmix, beta, eps=eps, full=True)
    return vals, tols


def vdn_subspace_target(q, tq, beta, avail=None, dedup=False, eps=0.0):
    def cur(idx, u):
        return vdn_q_tot(u)

    n = q.shape[-2]

    def s(idx, qs):
        return (n + 8) * vdn_scale(qs)

    return _target(q, tq, cur, cur, s, s, beta, avail, dedup, eps)


# --------------------------------------------------------------------------
# Theorem 1 pieces (single estimator, deduplicated subspace)
# --------------------------------------------------------------------------


def theorem1_terms(q, mix, beta):
    """Per state: (sm over U-hat, sm over U, bound, |U - U-hat|).

    U-hat is the set union of Algorithm 1 (greedy joint action once), the bound
    is step (6)-(11) of the proof: 2 max_U |Q_tot| * D / (D + exp(beta (Q(u*) - Q(u')))).
    States where U - U-hat is empty get bound = nan and D = 0.
    """
    lead = _lead(q, 2)
    n, K = q.shape[-2:]
    greedy = greedy_actions(q)
    sub = np.zeros(lead)
    full = np.zeros(lead)
    bound = np.zeros(lead)
    size = np.zeros(lead, dtype=np.int64)
    for idx in np.ndindex(*lead):
        qs = q[idx].tolist()
        m = _state_mix(mix, idx)
        g = [int(x) for x in greedy[idx]]
        uhat = set()
        for a in range(n):
            for k in range(K):
                u = list(g)
                u[a] = k
                uhat.add(tuple(u))
        qt = {}
        for u in itertools.product(range(K), repeat=n):
            qt[u] = qmix_q_tot([qs[b][u[b]] for b in range(n)], *m)
        rest = [u for u in qt if u not in uhat]
        sub[idx] = softmax_value_scalar([qt[u] for u in sorted(uhat)],
                                        [qt[u] for u in sorted(uhat)], beta)
        allu = list(qt)
        full[idx] = softmax_value_scalar([qt[u] for u in allu], [qt[u] for u in allu], beta)
        size[idx] = len(rest)
        assert len(rest) == K ** n - len(uhat)
        if not rest:
            bound[idx] = math.nan
            continue
        q_star = max(qt.values())
        q_prime = max(qt[u] for u in rest)
        x = beta * (q_star - q_prime)
        r_term = 2.0 * max(abs(v) for v in qt.values())
        denom = len(rest) + (math.exp(x) if x < 700 else math.inf)
        bound[idx] = r_term * len(rest) / denom
    return sub, full, bound, size


# --------------------------------------------------------------------------
# returns
# --------------------------------------------------------------------------


def discounted_returns(rewards, mask, gamma):
    """R_t = sum_k gamma^k r_{t+k} up to (excluding) the first step with mask 0;
    0 where mask is 0.  rewards/mask: (B, T) or (B, T, A)."""
    r = rewards if rewards.ndim == 3 else rewards[:, :, None]
    m = mask if mask.ndim == 3 else mask[:, :, None]
    B, T, A = r.shape
    out = np.zeros((B, T, A))
    for b in range(B):
        for a in range(A):
            ma = m[b, :, a if m.shape[2] > 1 else 0]
            for t in range(T):
                if ma[t] == 0:
                    continue
                total = 0.0
                disc = 1.0
                j = t
                while j < T and ma[j] != 0:
                    total += disc * float(r[b, j, a])
                    disc *= gamma
                    j += 1
                out[b, t, a] = total
    return out if rewards.ndim == 3 else out[:, :, 0]


def lambda_returns(rewards, next_values, terminated, mask, gamma, lam):
    """G_t = r_t + gamma (1 - d_t) ((1 - lam) V_{t+1} + lam G_{t+1}), with G_{t+1}
    replaced by V_{t+1} at the last valid step (mask cut or array end);
    0 where mask is 0.  V_{t+1} = next_values[:, t].  All (B, T) or (B, T, 1)."""
    squeeze = rewards.ndim == 2

    def three(x):
        return x[:, :, None] if x.ndim == 2 else x

    r, v, d, m = (three(x) for x in (rewards, next_values, terminated, mask))
    B, T, A = r.shape
    out = np.zeros((B, T, A))

    def col(x, b, t, a):
        return float(x[b, t, a if x.shape[2] > 1 else 0])

    for b in range(B):
        for a in range(A):
            g_next = None
            for t in range(T - 1, -1, -1):
                if col(m, b, t, a) == 0:
                    out[b, t, a] = 0.0
                    g_next = None
                    continue
                last = t == T - 1 or col(m, b, t + 1, a) == 0
                vt1 = col(v, b, t, a)
                boot = vt1 if last else (1.0 - lam) * vt1 + lam * g_next
                g = col(r, b, t, a) + gamma * (1.0 - col(d, b, t, a)) * boot
                out[b, t, a] = g
                g_next = g
    return out[:, :, 0] if squeeze else out
