//! Fused RES targets for QMIX: Eq. 19 over the greedy subspace (Algorithm 1), and the softmax over
//! the whole joint action space (for small problems and Theorem 1).
//!
//! Q_tot(q) = elu(q·w1 + b1)·w2 + b2 per state, with w1 (n, E), b1 (E), w2 (E), b2 scalar.
//! The subspace kernel never builds the (n, K, n) joint actions: the hidden layer of joint action
//! (k for agent a, greedy for the others) is h_greedy + (q[a, k] - q[a, g_a])·w1[a, :].

use faer::{Accum, MatMut, MatRef, Par};

use crate::error::{beta_as, check_len, try_filled, KernelError, Result};
#[cfg(target_arch = "x86_64")]
use crate::packed;
use crate::real::{elu, elu_fast, reduce_lanes, simd_dispatch, softmax_mean, OnlineSoftmax, Real, LANES};
use crate::subspace::{validate_subspace_buffers, Dims};
use crate::tasks::{self, STATES_PER_TASK};

/// Per-state QMIX mixing weights of a batch, row-major: w1 (S, n, E), b1 (S, E), w2 (S, E), b2 (S).
#[derive(Clone, Copy, Debug)]
pub struct QMixWeights<'a, T> {
    pub w1: &'a [T],
    pub b1: &'a [T],
    pub w2: &'a [T],
    pub b2: &'a [T],
    /// E, the mixing embedding size.
    pub embed: usize,
}

/// The mixing weights of one state.
#[derive(Clone, Copy)]
struct StateMix<'a, T> {
    w1: &'a [T],
    b1: &'a [T],
    w2: &'a [T],
    b2: T,
}

impl<'a, T: Real> QMixWeights<'a, T> {
    /// Checks every buffer against S, n and E; `name` is the argument ("mix" or "target_mix").
    pub fn validate(&self, name: &str, dims: Dims) -> Result<()> {
        if self.embed == 0 {
            return Err(KernelError::Shape(format!("{name}.w1: the embedding size E is 0")));
        }
        let (s, n, e) = (dims.states, dims.agents, self.embed);
        // E comes from the caller unchecked: S·n·E may not fit a usize
        let (Some(se), Some(sne)) = (s.checked_mul(e), s.checked_mul(n).and_then(|x| x.checked_mul(e))) else {
            return Err(KernelError::Value(format!("{name}.w1: S·n·E = {s}·{n}·{e} overflows the address space")));
        };
        check_len(&format!("{name}.w1"), self.w1.len(), sne)?;
        check_len(&format!("{name}.b1"), self.b1.len(), se)?;
        check_len(&format!("{name}.w2"), self.w2.len(), se)?;
        check_len(&format!("{name}.b2"), self.b2.len(), s)
    }

    #[inline(always)]
    fn state(&self, s: usize, n: usize) -> StateMix<'a, T> {
        let e = self.embed;
        StateMix {
            w1: &self.w1[s * n * e..(s + 1) * n * e],
            b1: &self.b1[s * e..(s + 1) * e],
            w2: &self.w2[s * e..(s + 1) * e],
            b2: self.b2[s],
        }
    }
}

/// `x[..len]`, where `len` is the compile-time embedding size `EF` when it is not 0: slicing
/// to a constant length lets the compiler unroll the hidden-unit loops and keep h in registers.
#[inline(always)]
fn fixed<T, const EF: usize>(x: &[T]) -> &[T] {
    if EF > 0 {
        &x[..EF]
    } else {
        x
    }
}

/// Hidden pre-activation of the greedy joint action: h = b1 + sum_a q[a, g_a]·w1[a, :].
#[inline(always)]
fn greedy_hidden<T: Real, const EF: usize>(q: &[T], g: &[usize], k: usize, mix: &StateMix<'_, T>, h: &mut [T]) {
    let e = h.len();
    if EF > 0 {
        // accumulate in registers: a local array of the constant size, stored once
        let mut acc = [T::zero(); EF];
        acc.copy_from_slice(&mix.b1[..EF]);
        for (a, &ga) in g.iter().enumerate() {
            let qa = q[a * k + ga];
            let w1a = &mix.w1[a * e..a * e + EF];
            for j in 0..EF {
                acc[j] = qa.mul_add(w1a[j], acc[j]);
            }
        }
        h[..EF].copy_from_slice(&acc);
        return;
    }
    h.copy_from_slice(mix.b1);
    for (a, &ga) in g.iter().enumerate() {
        let qa = q[a * k + ga];
        for (hj, &w) in h.iter_mut().zip(&mix.w1[a * e..(a + 1) * e]) {
            *hj = qa.mul_add(w, *hj);
        }
    }
}

/// sum_j elu(h_j)·w2_j: the second layer of QMIX (without b2) at the greedy joint action, whose
/// hidden pre-activation is h. Fixed-width lane accumulators, E contiguous, LANES hidden units
/// per step, so the loop vectorizes, elu included; a last partial step (E % LANES) is a masked
/// full step. Once per state and network, so the horizontal sum at the end costs little.
#[inline(always)]
fn greedy_value<T: Real, const EF: usize>(h: &[T], w2: &[T]) -> T {
    let (h, w2) = (fixed::<T, EF>(h), fixed::<T, EF>(w2));
    let mut acc = [T::zero(); LANES];
    let (hc, vc) = (h.chunks_exact(LANES), w2.chunks_exact(LANES));
    let (hr, vr) = (hc.remainder(), vc.remainder());
    for (hh, vv) in hc.zip(vc) {
        let hh: &[T; LANES] = hh.try_into().expect("chunks_exact");
        let vv: &[T; LANES] = vv.try_into().expect("chunks_exact");
        for l in 0..LANES {
            acc[l] = elu_fast(hh[l]).mul_add(vv[l], acc[l]);
        }
    }
    let rem = hr.len().min(vr.len());
    if rem > 0 {
        let (mut th, mut tv) = ([T::zero(); LANES], [T::zero(); LANES]);
        th[..rem].copy_from_slice(&hr[..rem]);
        tv[..rem].copy_from_slice(&vr[..rem]);
        for l in 0..LANES {
            let next = elu_fast(th[l]).mul_add(tv[l], acc[l]);
            acc[l] = if l < rem { next } else { acc[l] };
        }
    }
    reduce_lanes(&acc)
}

/// Q_tot of the joint actions (k for agent a, greedy for the others) for the actions k of
/// `row` (at most W of agent a's utilities), one SIMD lane each:
/// out_k = sum_j elu(fma(q[a, k] - q[a, g_a], w1a_j, h_j))·w2_j + b2, j in order, one fused
/// multiply-add per term (the arithmetic of every non-greedy entry, on every path: see
/// `packed`); the greedy action's entry (index `greedy_at` of `row`, if there) gets `greedy`.
/// h, w1[a] and w2 are broadcast once per hidden unit for W entries, and no entry needs a
/// horizontal sum.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn agent_values_by_lanes<T: Real, const EF: usize, const W: usize>(
    h: &[T],
    row: &[T],
    qg: T,
    w1a: &[T],
    w2: &[T],
    b2: T,
    greedy: T,
    greedy_at: usize,
    out: &mut [T],
) {
    let (h, w1a, w2) = (fixed::<T, EF>(h), fixed::<T, EF>(w1a), fixed::<T, EF>(w2));
    let m = row.len().min(out.len()).min(W);
    let mut d = [T::zero(); W]; // idle lanes: delta 0 (the greedy joint action), dropped
    for l in 0..m {
        d[l] = row[l] - qg;
    }
    let mut acc = [T::zero(); W];
    for ((&hj, &wj), &vj) in h.iter().zip(w1a).zip(w2) {
        for l in 0..W {
            acc[l] = elu_fast(d[l].mul_add(wj, hj)).mul_add(vj, acc[l]);
        }
    }
    for l in 0..m {
        out[l] = if l == greedy_at { greedy } else { acc[l] + b2 };
    }
}

/// Q_tot of one network at every entry (a, k) of one state's subspace, into `out` (n·K), and
/// returned at the greedy joint action, which is computed once and copied to its n entries;
/// every other entry is a rank-one update of the greedy hidden layer, the K actions of one agent
/// side by side in the lanes (8 lanes for K <= 8, else 16).
#[inline(always)]
fn subspace_q_tot<T: Real, const EF: usize>(q: &[T], g: &[usize], k: usize, mix: &StateMix<'_, T>, h: &mut [T], out: &mut [T]) -> T {
    let e = h.len();
    greedy_hidden::<T, EF>(q, g, k, mix, h);
    let h: &[T] = h;
    let greedy = greedy_value::<T, EF>(h, mix.w2) + mix.b2;
    for (a, &ga) in g.iter().enumerate() {
        let w1a = &mix.w1[a * e..(a + 1) * e];
        let row = &q[a * k..(a + 1) * k];
        let (qg, out) = (row[ga], &mut out[a * k..(a + 1) * k]);
        if k <= 8 {
            agent_values_by_lanes::<T, EF, 8>(h, row, qg, w1a, mix.w2, mix.b2, greedy, ga, out);
            continue;
        }
        for (c, (rc, oc)) in row.chunks(16).zip(out.chunks_mut(16)).enumerate() {
            let at = ga.wrapping_sub(c * 16); // >= 16 (no lane) unless the greedy action is here
            agent_values_by_lanes::<T, EF, 16>(h, rc, qg, w1a, mix.w2, mix.b2, greedy, at, oc);
        }
    }
    greedy
}

/// The greedy action of every agent of one state, as `subspace::greedy_of_state` (the first
/// maximum over available actions; the first NaN wins over any number), in two branch-free
/// passes over lanes of 16 actions: the maximum (and whether a NaN is there), then the first
/// action that attains it. Random utilities make a one-pass argmax's branches unpredictable.
#[inline(always)]
fn greedy_branch_free<T: Real>(q: &[T], avail: Option<&[u8]>, k: usize, g: &mut [usize]) {
    if k <= 8 {
        greedy_lanes::<T, 8>(q, avail, k, g)
    } else {
        greedy_lanes::<T, 16>(q, avail, k, g)
    }
}

/// Actions `c·W..(c + 1)·W` of one agent's `row` and whether each is available, padded with
/// -inf / unavailable. A function, not a closure, so it inlines with the SIMD features of its
/// caller.
#[inline(always)]
fn action_lanes<T: Real, const W: usize>(row: &[T], avail: Option<&[u8]>, c: usize) -> ([T; W], [bool; W]) {
    let (mut v, mut ok) = ([T::neg_infinity(); W], [false; W]);
    let chunk = &row[c * W..((c + 1) * W).min(row.len())];
    for l in 0..chunk.len() {
        v[l] = chunk[l];
        ok[l] = avail.is_none_or(|av| av[c * W + l] != 0);
    }
    (v, ok)
}

/// [`greedy_branch_free`] over lanes of W actions.
#[inline(always)]
fn greedy_lanes<T: Real, const W: usize>(q: &[T], avail: Option<&[u8]>, k: usize, g: &mut [usize]) {
    for (a, ga) in g.iter_mut().enumerate() {
        let row = &q[a * k..(a + 1) * k];
        let av = avail.map(|av| &av[a * k..(a + 1) * k]);
        let chunks = k.div_ceil(W);
        let (mut mx, mut nan) = ([T::neg_infinity(); W], [false; W]);
        for c in 0..chunks {
            let (v, ok) = action_lanes::<T, W>(row, av, c);
            for l in 0..W {
                nan[l] |= ok[l] & v[l].is_nan();
                mx[l] = if ok[l] && v[l] > mx[l] { v[l] } else { mx[l] };
            }
        }
        let any_nan = nan.iter().fold(false, |x, &y| x | y);
        let mut m = T::neg_infinity();
        let mut half = W;
        while half > 1 {
            // a tree of maxima (the maximum is exact in any order; NaN never enters mx)
            half /= 2;
            for l in 0..half {
                mx[l] = if mx[l + half] > mx[l] { mx[l + half] } else { mx[l] };
            }
        }
        m = if mx[0] > m { mx[0] } else { m };
        let mut best = usize::MAX;
        for c in 0..chunks {
            let (v, ok) = action_lanes::<T, W>(row, av, c);
            let mut first = W;
            for l in (0..W).rev() {
                let hit = ok[l] && (if any_nan { v[l].is_nan() } else { v[l] == m });
                first = if hit { l } else { first };
            }
            if first < W {
                best = c * W + first;
                break;
            }
        }
        // every agent has an available action (validated), so a hit exists; 0 is a safe default
        *ga = if best == usize::MAX { 0 } else { best };
    }
}

/// The inputs of the fused target that every task reads.
struct FusedArgs<'a, T> {
    agent_qs: &'a [T],
    target_agent_qs: &'a [T],
    mix: QMixWeights<'a, T>,
    target_mix: QMixWeights<'a, T>,
    avail: Option<&'a [u8]>,
    dims: Dims,
    beta: T,
    dedup: bool,
}

impl<'a, T: Real> FusedArgs<'a, T> {
    /// The same arguments typed as f32, when T is f32 (for the f32-only AVX-512 path).
    #[cfg(target_arch = "x86_64")]
    fn as_f32(&self) -> Option<FusedArgs<'a, f32>> {
        let mix = |m: &QMixWeights<'a, T>| -> Option<QMixWeights<'a, f32>> {
            Some(QMixWeights { w1: T::as_f32(m.w1)?, b1: T::as_f32(m.b1)?, w2: T::as_f32(m.w2)?, b2: T::as_f32(m.b2)?, embed: m.embed })
        };
        Some(FusedArgs {
            agent_qs: T::as_f32(self.agent_qs)?,
            target_agent_qs: T::as_f32(self.target_agent_qs)?,
            mix: mix(&self.mix)?,
            target_mix: mix(&self.target_mix)?,
            avail: self.avail,
            dims: self.dims,
            beta: T::as_f32(std::slice::from_ref(&self.beta))?[0],
            dedup: self.dedup,
        })
    }
}

/// The counted entries of one state's subspace, in the order the softmax sums them: the
/// entries (a, k) with k != g_a in row-major order, then the greedy joint action once per counted
/// copy (n copies, or 1 with dedup). One order for every code path, so all give the same bits.
struct Entries {
    /// whether entry a·K + k counts (k != g_a); false in the padding to a multiple of 16
    counted: Vec<bool>,
    /// a·K + k of each counted entry, in order (one spare slot for the branch-free build);
    /// filled only if `list`
    flat: Vec<usize>,
    list: bool,
    /// how many entries count, greedy copies excluded
    len: usize,
    /// how many copies of the greedy joint action count
    greedy_copies: usize,
}

impl Entries {
    fn new(n: usize, k: usize, list: bool) -> Self {
        let padded = (n * k).div_ceil(16) * 16;
        Self { counted: vec![false; padded], flat: vec![0; n * k + 1], list, len: 0, greedy_copies: 0 }
    }

    /// Fills the entries of a state with greedy actions `g` and availability `avail` (n·K).
    /// The same rule as `subspace::counts`, which every other target uses (test
    /// `entries_count_what_subspace_counts_counts`), written as two passes that vectorize: with
    /// per-entry `counts` calls the SMAC-like target took 7 % longer.
    #[inline(always)]
    fn fill(&mut self, g: &[usize], k: usize, avail: Option<&[u8]>, dedup: bool) {
        let per = g.len() * k;
        match avail {
            Some(av) => self.counted[..per].iter_mut().zip(av).for_each(|(c, &x)| *c = x != 0),
            None => self.counted[..per].fill(true),
        }
        for (a, &ga) in g.iter().enumerate() {
            self.counted[a * k + ga] = false;
        }
        self.len = self.counted[..per].iter().map(|&c| usize::from(c)).sum();
        // the greedy action is available (it is the argmax over available actions), so all n
        // copies count, or only agent 0's with dedup
        self.greedy_copies = if dedup { 1 } else { g.len() };
        if self.list {
            // branch-free: each entry is written at the next slot, which advances only if it
            // counts (random availability makes that branch unpredictable)
            let mut len = 0;
            for (i, &c) in self.counted[..per].iter().enumerate() {
                self.flat[len] = i;
                len += usize::from(c);
            }
        }
    }
}

/// How one task evaluates Q_tot of one network at the counted entries of one state's subspace.
/// A trait with `#[inline(always)]` methods rather than a closure: a closure's body is compiled
/// without the SIMD features of the function that calls it (and `mul_add` becomes a libm call).
trait SubspaceQTot<T: Real> {
    /// Whether `q_tot` reads `Entries::flat`.
    const NEEDS_LIST: bool;

    /// The greedy actions of one state (`greedy_branch_free`).
    #[inline(always)]
    fn greedy(&mut self, q: &[T], avail: Option<&[u8]>, k: usize, g: &mut [usize]) {
        greedy_branch_free(q, avail, k, g)
    }

    /// Q_tot(mix; q at each counted entry) into `out[..entries.len]`, in entry order (`out`
    /// may be written up to the next multiple of 16 beyond); returns Q_tot at the greedy joint
    /// action.
    fn q_tot(&mut self, q: &[T], g: &[usize], mix: &StateMix<'_, T>, entries: &Entries, out: &mut [T]) -> T;
}

/// The portable lane layout ([`subspace_q_tot`]); `EF` as in [`fused_task_body`].
struct LanesQTot<T, const EF: usize> {
    k: usize,
    h: Vec<T>,
    /// Q_tot at every entry (a, k) of the state, n·K
    all: Vec<T>,
}

impl<T: Real, const EF: usize> SubspaceQTot<T> for LanesQTot<T, EF> {
    const NEEDS_LIST: bool = true;

    #[inline(always)]
    fn q_tot(&mut self, q: &[T], g: &[usize], mix: &StateMix<'_, T>, entries: &Entries, out: &mut [T]) -> T {
        let greedy = subspace_q_tot::<T, EF>(q, g, self.k, mix, &mut self.h, &mut self.all);
        for (o, &i) in out.iter_mut().zip(&entries.flat[..entries.len]) {
            *o = self.all[i];
        }
        greedy
    }
}

/// Q_tot at the joint action (k for agent a, g for the others), from its full utility vector:
/// sum_j elu(b1_j + sum_b u_b·w1[b, j])·w2_j + b2, b in order (one fused multiply-add per term).
fn q_tot_of_entry<T: Real>(q: &[T], g: &[usize], k: usize, a: usize, action: usize, mix: &StateMix<'_, T>) -> T {
    let e = mix.b1.len();
    let mut total = T::zero();
    for j in 0..e {
        let mut h = mix.b1[j];
        for (b, &gb) in g.iter().enumerate() {
            let u = if b == a { q[a * k + action] } else { q[b * k + gb] };
            h = u.mul_add(mix.w1[b * e + j], h);
        }
        total = elu_fast(h).mul_add(mix.w2[j], total);
    }
    total + mix.b2
}

/// Recomputes, from the full utility vectors, the Q_tot of the counted entries (in `out`, in
/// entry order) of every agent a whose greedy utility q[a, g_a] is not finite. The rank-one
/// update h(g) + (q[a, k] - q[a, g_a])·w1[a] of the fast paths holds only for a finite q[a, g_a]:
/// a row of -inf utilities gives -inf - (-inf) = NaN where the joint action's own hidden layer
/// is -inf, whose elu is -1 (what the torch reference computes). Costs one test per agent when
/// every greedy utility is finite (always, but for such rows).
#[inline(always)]
fn at_infinite_greedy<T: Real>(q: &[T], g: &[usize], k: usize, mix: &StateMix<'_, T>, entries: &Entries, out: &mut [T]) {
    if g.iter().enumerate().all(|(a, &ga)| q[a * k + ga].is_finite()) {
        return;
    }
    recompute_infinite_greedy(q, g, k, mix, entries, out);
}

#[cold]
#[inline(never)]
fn recompute_infinite_greedy<T: Real>(q: &[T], g: &[usize], k: usize, mix: &StateMix<'_, T>, entries: &Entries, out: &mut [T]) {
    let counted = entries.counted[..g.len() * k].iter().enumerate().filter(|(_, &c)| c).map(|(i, _)| i);
    for (slot, i) in counted.enumerate() {
        let (a, action) = (i / k, i % k);
        if !q[a * k + g[a]].is_finite() {
            out[slot] = q_tot_of_entry(q, g, k, a, action, mix);
        }
    }
}

/// The states `first..first + out.len()`, one after the other (the body of one task): greedy
/// actions, the counted entries, Q_tot at them for the current network (logits) and the target
/// network (values), and the softmax-weighted mean. Scratch is allocated once per task, none
/// per state.
#[inline(always)]
fn fused_states<T: Real, Q: SubspaceQTot<T>>(args: &FusedArgs<'_, T>, first: usize, out: &mut [T], greedy_out: &mut [i64], eval: &mut Q) {
    let (n, k, per) = (args.dims.agents, args.dims.actions, args.dims.per_state());
    let mut g = vec![0usize; n];
    let mut entries = Entries::new(n, k, Q::NEEDS_LIST);
    // room for the padded packed entries (a multiple of 16, plus one vector stored past them)
    // and then the greedy copies
    let slots = per.div_ceil(16) * 16 + 16 + n;
    let (mut logits, mut values) = (vec![T::zero(); slots], vec![T::zero(); slots]);
    let every = vec![true; slots];
    for (i, o) in out.iter_mut().enumerate() {
        let s = first + i;
        let q = &args.agent_qs[s * per..(s + 1) * per];
        let qt = &args.target_agent_qs[s * per..(s + 1) * per];
        let av = args.avail.map(|av| &av[s * per..(s + 1) * per]);
        eval.greedy(q, av, k, &mut g);
        entries.fill(&g, k, av, args.dedup);
        let (m, mt) = (args.mix.state(s, n), args.target_mix.state(s, n));
        let greedy_logit = eval.q_tot(q, &g, &m, &entries, &mut logits);
        at_infinite_greedy(q, &g, k, &m, &entries, &mut logits);
        let greedy_value = eval.q_tot(qt, &g, &mt, &entries, &mut values);
        at_infinite_greedy(qt, &g, k, &mt, &entries, &mut values);
        let (len, total) = (entries.len, entries.len + entries.greedy_copies);
        logits[len..total].fill(greedy_logit);
        values[len..total].fill(greedy_value);
        *o = softmax_mean(&logits[..total], args.beta, &values[..total], &every[..total]);
        for (dst, &src) in greedy_out[i * n..(i + 1) * n].iter_mut().zip(&g) {
            *dst = src as i64;
        }
    }
}

/// [`fused_states`] with the portable lane layout. `EF` is the embedding size when it is known
/// at compile time (32, QMIX's default), else 0.
#[inline(always)]
fn fused_task_body<T: Real, const EF: usize>(args: &FusedArgs<'_, T>, first: usize, out: &mut [T], greedy_out: &mut [i64]) {
    let per = args.dims.per_state();
    let mut eval = LanesQTot::<T, EF> { k: args.dims.actions, h: vec![T::zero(); args.mix.embed], all: vec![T::zero(); per] };
    fused_states(args, first, out, greedy_out, &mut eval);
}

#[inline(always)]
fn fused_task_e32<T: Real>(args: &FusedArgs<'_, T>, first: usize, out: &mut [T], greedy_out: &mut [i64]) {
    fused_task_body::<T, 32>(args, first, out, greedy_out)
}

#[inline(always)]
fn fused_task_any<T: Real>(args: &FusedArgs<'_, T>, first: usize, out: &mut [T], greedy_out: &mut [i64]) {
    fused_task_body::<T, 0>(args, first, out, greedy_out)
}

simd_dispatch!(fn fused_task_fixed<T>(args: &FusedArgs<'_, T>, first: usize, out: &mut [T], greedy_out: &mut [i64]) => fused_task_e32);
simd_dispatch!(fn fused_task_dyn<T>(args: &FusedArgs<'_, T>, first: usize, out: &mut [T], greedy_out: &mut [i64]) => fused_task_any);

/// The packed AVX-512 layout for f32 (`packed::packed_values`); same bits as [`LanesQTot`].
/// Only built by [`fused_task_packed`], which checks the CPU. `EF` as in [`fused_task_body`].
#[cfg(target_arch = "x86_64")]
struct PackedQTot<const EF: usize> {
    k: usize,
    h: Vec<f32>,
    /// w1 transposed, (E, MAX_AGENTS): columns >= n stay 0 and are never selected
    w1t: Vec<f32>,
    /// the agent of each flat entry a·K + k, padded like `Entries::counted`
    agent_of: Vec<i32>,
    /// delta and agent of each packed entry, padded to a multiple of 16 with 0
    deltas: Vec<f32>,
    agents: Vec<i32>,
}

#[cfg(target_arch = "x86_64")]
impl<const EF: usize> PackedQTot<EF> {
    fn new(n: usize, k: usize, e: usize) -> Self {
        let padded = (n * k).div_ceil(packed::WIDTH) * packed::WIDTH;
        let agent_of = (0..padded).map(|i| (i / k).min(n - 1) as i32).collect();
        let slots = padded + packed::WIDTH;
        Self { k, h: vec![0.0; e], w1t: vec![0.0; e * packed::MAX_AGENTS], agent_of, deltas: vec![0.0; slots], agents: vec![0; slots] }
    }
}

#[cfg(target_arch = "x86_64")]
impl<const EF: usize> SubspaceQTot<f32> for PackedQTot<EF> {
    const NEEDS_LIST: bool = false;

    #[inline(always)]
    fn greedy(&mut self, q: &[f32], avail: Option<&[u8]>, k: usize, g: &mut [usize]) {
        if k <= packed::WIDTH {
            // SAFETY: only `fused_task_packed` builds a PackedQTot, after checking AVX-512.
            unsafe { packed::greedy_actions16(q, avail, k, g) }
        } else {
            greedy_branch_free(q, avail, k, g)
        }
    }

    #[inline(always)]
    fn q_tot(&mut self, q: &[f32], g: &[usize], mix: &StateMix<'_, f32>, entries: &Entries, out: &mut [f32]) -> f32 {
        use packed::{pack_entries, packed_values, MAX_AGENTS, WIDTH};
        let (k, e, n) = (self.k, self.h.len(), g.len());
        greedy_hidden::<f32, EF>(q, g, k, mix, &mut self.h);
        let greedy = greedy_value::<f32, EF>(&self.h, mix.w2) + mix.b2;
        let mut qg = [0f32; MAX_AGENTS];
        for (a, &ga) in g.iter().enumerate() {
            qg[a] = q[a * k + ga];
        }
        // w1ᵀ by plain copies: measured faster than masked gathers (one per hidden unit) here
        for (a, w1a) in mix.w1[..n * e].chunks_exact(e).enumerate() {
            for (dst, &w) in self.w1t.chunks_exact_mut(MAX_AGENTS).zip(w1a) {
                dst[a] = w;
            }
        }
        // SAFETY: only `fused_task_packed` builds a PackedQTot, after checking AVX-512F and
        // n <= MAX_AGENTS (so every agent index selects a real column).
        unsafe {
            let len = pack_entries(q, &qg, &entries.counted, &self.agent_of, &mut self.deltas, &mut self.agents);
            debug_assert_eq!(len, entries.len);
            let used = len.div_ceil(WIDTH) * WIDTH;
            packed_values(&self.h, &self.w1t, mix.w2, mix.b2, &self.deltas[..used], &self.agents[..used], &mut out[..used]);
        }
        greedy
    }
}

/// [`fused_states`] for f32 with the entries of all agents packed into full vectors.
///
/// # Safety
/// The CPU must support the features enabled here (`real::has_avx512`), and n <= packed::MAX_AGENTS.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512dq,avx512vl,avx2,fma,bmi2")]
unsafe fn fused_task_packed(args: &FusedArgs<'_, f32>, first: usize, out: &mut [f32], greedy_out: &mut [i64]) {
    let (n, k, e) = (args.dims.agents, args.dims.actions, args.mix.embed);
    if e == 32 {
        fused_states(args, first, out, greedy_out, &mut PackedQTot::<32>::new(n, k, e));
    } else {
        fused_states(args, first, out, greedy_out, &mut PackedQTot::<0>::new(n, k, e));
    }
}

fn fused_task<T: Real>(args: &FusedArgs<'_, T>, first: usize, out: &mut [T], greedy_out: &mut [i64]) {
    #[cfg(target_arch = "x86_64")]
    if args.dims.agents <= packed::MAX_AGENTS && crate::real::has_avx512() {
        if let (Some(args32), Some(out32)) = (args.as_f32(), T::as_f32_mut(out)) {
            // SAFETY: the features are present (checked above) and n <= MAX_AGENTS.
            unsafe { fused_task_packed(&args32, first, out32, greedy_out) };
            return;
        }
    }
    if args.mix.embed == 32 {
        fused_task_fixed(args, first, out, greedy_out)
    } else {
        fused_task_dyn(args, first, out, greedy_out)
    }
}

/// The fused RES target of QMIX (Eq. 19 over the greedy subspace, double estimators).
///
/// For each state s: g = greedy actions of `agent_qs` over available actions; for each counted
/// entry (a, k) of the subspace (see `subspace::counts`), logit = Q_tot(mix; agent_qs at the joint
/// action) and value = Q_tot(target_mix; target_agent_qs at the same joint action);
/// `out[s] = sum softmax(beta·logit)·value`, `greedy_out[s, :] = g`.
///
/// Shapes: agent_qs, target_agent_qs (S, n, K); avail (S, n, K) 0/1 bytes or None; out (S);
/// greedy_out (S, n). Results do not depend on the thread count: each state is one sequential
/// loop; the batch is split into tasks of `STATES_PER_TASK` states (see `tasks`).
#[allow(clippy::too_many_arguments)]
pub fn qmix_subspace_target<T: Real>(
    agent_qs: &[T],
    target_agent_qs: &[T],
    mix: QMixWeights<'_, T>,
    target_mix: QMixWeights<'_, T>,
    avail: Option<&[u8]>,
    dims: Dims,
    beta: f64,
    dedup: bool,
    out: &mut [T],
    greedy_out: &mut [i64],
) -> Result<()> {
    let beta = beta_as::<T>(beta)?;
    validate_subspace_buffers(agent_qs, target_agent_qs, avail, dims, out, greedy_out)?;
    mix.validate("mix", dims)?;
    target_mix.validate("target_mix", dims)?;
    if target_mix.embed != mix.embed {
        // Allowed in principle, but the scratch layout below assumes one E; say so clearly.
        return Err(KernelError::Shape(format!("target_mix.w1: embedding size {} differs from mix.w1's {}", target_mix.embed, mix.embed)));
    }
    let args = FusedArgs { agent_qs, target_agent_qs, mix, target_mix, avail, dims, beta, dedup };
    let n = dims.agents;
    tasks::for_each_task_pair(out, STATES_PER_TASK, greedy_out, STATES_PER_TASK * n, |task, out, greedy_out| {
        fused_task(&args, task * STATES_PER_TASK, out, greedy_out);
    });
    Ok(())
}

/// Joint actions evaluated per faer product in the full-space target.
const JOINT_BLOCK: usize = 512;

/// Number of joint actions K^n, or an error above `max_joint_actions` (or on overflow).
pub fn joint_action_count(dims: Dims, max_joint_actions: usize) -> Result<usize> {
    let count = u32::try_from(dims.agents).ok().and_then(|n| dims.actions.checked_pow(n));
    match count {
        Some(c) if c <= max_joint_actions => Ok(c),
        _ => Err(KernelError::Value(format!(
            "full_space_target: K**n = {}**{} joint actions exceeds max_joint_actions = {max_joint_actions}; \
             use the greedy subspace (qmix_subspace_target) or raise max_joint_actions",
            dims.actions, dims.agents
        ))),
    }
}

/// Q_tot of a block of joint actions: `utilities` (J, n) -> `out` (J), through `hidden` (J, E).
fn mix_block<T: Real>(utilities: &[T], rows: usize, n: usize, mix: &StateMix<'_, T>, hidden: &mut [T], out: &mut [T]) {
    let e = mix.b1.len();
    let lhs = MatRef::from_row_major_slice(&utilities[..rows * n], rows, n);
    let rhs = MatRef::from_row_major_slice(mix.w1, n, e);
    let mut dst = MatMut::from_row_major_slice_mut(&mut hidden[..rows * e], rows, e);
    faer::linalg::matmul::matmul(&mut dst, Accum::Replace, lhs, rhs, T::one(), Par::Seq);
    for (j, o) in out[..rows].iter_mut().enumerate() {
        let row = &hidden[j * e..(j + 1) * e];
        let mut acc = T::zero();
        for ((&x, &b), &w) in row.iter().zip(mix.b1).zip(mix.w2) {
            acc += elu(x + b) * w;
        }
        *o = acc + mix.b2;
    }
}

/// Softmax over every joint action (K^n of them), double estimators:
/// `out[s] = sum_u softmax_u(beta·Q_tot(mix; agent_qs, u))·Q_tot(target_mix; target_agent_qs, u)`.
///
/// Shapes as [`qmix_subspace_target`], without availability. Joint actions are enumerated in
/// blocks; each block's hidden layer is one (J, n)·(n, E) product (faer, sequential).
#[allow(clippy::too_many_arguments)]
pub fn full_space_target<T: Real>(
    agent_qs: &[T],
    target_agent_qs: &[T],
    mix: QMixWeights<'_, T>,
    target_mix: QMixWeights<'_, T>,
    dims: Dims,
    beta: f64,
    max_joint_actions: usize,
    out: &mut [T],
) -> Result<()> {
    let beta = beta_as::<T>(beta)?;
    let dims = dims.checked()?;
    let joint = joint_action_count(dims, max_joint_actions)?;
    let per = dims.per_state();
    check_len("agent_qs", agent_qs.len(), dims.states * per)?;
    check_len("target_agent_qs", target_agent_qs.len(), dims.states * per)?;
    mix.validate("mix", dims)?;
    target_mix.validate("target_mix", dims)?;
    check_len("out", out.len(), dims.states)?;
    let (n, k) = (dims.agents, dims.actions);
    // scratch of one state: blocks of at most JOINT_BLOCK joint actions (fewer if K**n is
    // smaller); E comes from the caller, so the hidden block is allocated fallibly
    let block = JOINT_BLOCK.min(joint);
    let hidden_len = block
        .checked_mul(mix.embed.max(target_mix.embed))
        .ok_or_else(|| KernelError::Value(format!("mix.w1: embedding size {} overflows the scratch", mix.embed)))?;
    let refused = std::sync::Mutex::new(None);
    // One task per state: a state is K**n joint actions, enough work to schedule on its own.
    tasks::for_each_item(out, 1, 1, |s, o| {
        let o = &mut o[0];
        let q = &agent_qs[s * per..(s + 1) * per];
        let qt = &target_agent_qs[s * per..(s + 1) * per];
        let (m, mt) = (mix.state(s, n), target_mix.state(s, n));
        let scratch = |len| try_filled("full_space_target", len, T::zero());
        let (mut u, mut ut, mut hidden) = match (scratch(block * n), scratch(block * n), scratch(hidden_len)) {
            (Ok(u), Ok(ut), Ok(hidden)) => (u, ut, hidden),
            (Err(e), _, _) | (_, Err(e), _) | (_, _, Err(e)) => {
                *refused.lock().unwrap_or_else(|p| p.into_inner()) = Some(e);
                return;
            }
        };
        let (mut logits, mut values) = (vec![T::zero(); block], vec![T::zero(); block]);
        let mut acc = OnlineSoftmax::new(beta);
        let mut start = 0;
        while start < joint {
            let rows = block.min(joint - start);
            for r in 0..rows {
                // Joint action index in row-major order over agents: agent n-1 varies fastest.
                let mut code = start + r;
                for a in (0..n).rev() {
                    let act = code % k;
                    code /= k;
                    u[r * n + a] = q[a * k + act];
                    ut[r * n + a] = qt[a * k + act];
                }
            }
            mix_block(&u, rows, n, &m, &mut hidden, &mut logits);
            mix_block(&ut, rows, n, &mt, &mut hidden, &mut values);
            for r in 0..rows {
                acc.push(logits[r], values[r]);
            }
            start += rows;
        }
        *o = acc.value();
    });
    match refused.into_inner().unwrap_or_else(|p| p.into_inner()) {
        Some(e) => Err(e),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::subspace::counts;

    /// n = 2, K = 2, E = 1: w1 = [1, 2], b1 = 0, w2 = 1, b2 = 0.5, q = [[0, 1], [-1, 0.5]].
    /// Greedy (1, 1): h = 1 + 1 = 2. Subspace entries (no dedup):
    /// a=0,k=0: h = 2 - 1 = 1 -> 1.5;  a=0,k=1: 2 -> 2.5;  a=1,k=0: 2 + 2(-1.5) = -1 -> e^-1 - 1 + 0.5;
    /// a=1,k=1: 2.5. With beta = 0 the target is the plain mean of the target values.
    #[allow(clippy::type_complexity)]
    fn case() -> ([f64; 4], [f64; 2], [f64; 1], [f64; 1], [f64; 1]) {
        ([0.0, 1.0, -1.0, 0.5], [1.0, 2.0], [0.0], [1.0], [0.5])
    }

    #[test]
    fn hand_computed_mean_at_beta_zero() {
        let (q, w1, b1, w2, b2) = case();
        let mix = QMixWeights { w1: &w1, b1: &b1, w2: &w2, b2: &b2, embed: 1 };
        let dims = Dims::new(1, 2, 2).unwrap();
        let (mut out, mut g) = ([0.0], [0i64; 2]);
        qmix_subspace_target(&q, &q, mix, mix, None, dims, 0.0, false, &mut out, &mut g).unwrap();
        let expect = (1.5 + 2.5 + ((-1f64).exp() - 0.5) + 2.5) / 4.0;
        assert!((out[0] - expect).abs() < 1e-12, "{} vs {expect}", out[0]);
        assert_eq!(g, [1, 1]);
        // dedup drops agent 1's copy of the greedy joint action
        qmix_subspace_target(&q, &q, mix, mix, None, dims, 0.0, true, &mut out, &mut g).unwrap();
        let expect = (1.5 + 2.5 + ((-1f64).exp() - 0.5)) / 3.0;
        assert!((out[0] - expect).abs() < 1e-12);
    }

    #[test]
    fn huge_beta_is_the_max() {
        let (q, w1, b1, w2, b2) = case();
        let mix = QMixWeights { w1: &w1, b1: &b1, w2: &w2, b2: &b2, embed: 1 };
        let dims = Dims::new(1, 2, 2).unwrap();
        let (mut out, mut g) = ([0.0], [0i64; 2]);
        qmix_subspace_target(&q, &q, mix, mix, None, dims, 1e4, false, &mut out, &mut g).unwrap();
        assert!((out[0] - 2.5).abs() < 1e-12);
        let mut full = [0.0];
        full_space_target(&q, &q, mix, mix, dims, 1e4, 16, &mut full).unwrap();
        assert!((full[0] - 2.5).abs() < 1e-12);
    }

    #[test]
    fn full_space_mean_at_beta_zero() {
        // All 4 joint actions: (0,0): h = 0 - 2 = -2; (0,1): 0 + 1 = 1; (1,0): 1 - 2 = -1; (1,1): 2.
        let (q, w1, b1, w2, b2) = case();
        let mix = QMixWeights { w1: &w1, b1: &b1, w2: &w2, b2: &b2, embed: 1 };
        let mut out = [0.0];
        full_space_target(&q, &q, mix, mix, Dims::new(1, 2, 2).unwrap(), 0.0, 4, &mut out).unwrap();
        let qs = [(-2f64).exp_m1(), 1.0, (-1f64).exp_m1(), 2.0];
        let expect = qs.iter().map(|x| x + 0.5).sum::<f64>() / 4.0;
        assert!((out[0] - expect).abs() < 1e-12);
    }

    #[test]
    fn full_space_refuses_large_spaces() {
        let dims = Dims::new(1, 20, 10).unwrap();
        assert!(joint_action_count(dims, 65536).is_err());
        assert!(joint_action_count(Dims::new(1, 100, 100).unwrap(), usize::MAX).is_err());
    }

    /// Deterministic pseudo-random numbers in [-1, 1).
    fn noise(seed: u64, len: usize) -> Vec<f64> {
        let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        (0..len)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                (x >> 11) as f64 / (1u64 << 52) as f64 - 1.0
            })
            .collect()
    }

    /// The target computed the plain way: every counted entry's Q_tot from its full utility
    /// vector (libm's expm1), then the softmax with libm's exp.
    #[allow(clippy::too_many_arguments)]
    fn naive(
        q: &[f64],
        tq: &[f64],
        w: &[Vec<f64>; 4],
        tw: &[Vec<f64>; 4],
        av: Option<&[u8]>,
        s: usize,
        n: usize,
        k: usize,
        e: usize,
        beta: f64,
        dedup: bool,
    ) -> Vec<f64> {
        let q_tot = |u: &[f64], w: &[Vec<f64>; 4], st: usize| {
            let mut y = w[3][st];
            for j in 0..e {
                let mut x = w[1][st * e + j];
                for (a, &ua) in u.iter().enumerate() {
                    x += ua * w[0][(st * n + a) * e + j];
                }
                y += elu(x) * w[2][st * e + j];
            }
            y
        };
        (0..s)
            .map(|st| {
                let qs = &q[st * n * k..(st + 1) * n * k];
                let tqs = &tq[st * n * k..(st + 1) * n * k];
                let avs = av.map(|a| &a[st * n * k..(st + 1) * n * k]);
                let g: Vec<usize> = (0..n)
                    .map(|a| {
                        let mut best = usize::MAX;
                        for kk in 0..k {
                            if avs.is_none_or(|v| v[a * k + kk] != 0) && (best == usize::MAX || qs[a * k + kk] > qs[a * k + best]) {
                                best = kk;
                            }
                        }
                        best
                    })
                    .collect();
                let (mut zs, mut vs) = (vec![], vec![]);
                for a in 0..n {
                    for kk in 0..k {
                        if !counts(avs, &g, a, kk, k, dedup) {
                            continue;
                        }
                        let mut u: Vec<f64> = (0..n).map(|b| qs[b * k + g[b]]).collect();
                        let mut ut: Vec<f64> = (0..n).map(|b| tqs[b * k + g[b]]).collect();
                        u[a] = qs[a * k + kk];
                        ut[a] = tqs[a * k + kk];
                        zs.push(beta * q_tot(&u, w, st));
                        vs.push(q_tot(&ut, tw, st));
                    }
                }
                let m = zs.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let ws: Vec<f64> = zs.iter().map(|z| (z - m).exp()).collect();
                ws.iter().zip(&vs).map(|(w, v)| w * v).sum::<f64>() / ws.iter().sum::<f64>()
            })
            .collect()
    }

    fn weights(seed: u64, s: usize, n: usize, e: usize) -> [Vec<f64>; 4] {
        let abs = |v: Vec<f64>| v.into_iter().map(f64::abs).collect::<Vec<_>>();
        [abs(noise(seed, s * n * e)), noise(seed + 1, s * e), abs(noise(seed + 2, s * e)), noise(seed + 3, s)]
    }

    #[test]
    #[cfg_attr(
        miri,
        ignore = "did not finish in 20 min under Miri; infinite_greedy_utilities_are_computed_from_the_joint_action runs both layouts and lane widths there"
    )]
    fn both_layouts_match_the_plain_computation() {
        // K = 5 (8 lanes), K = 16 and K = 20 (16 lanes, one partial block); E = 32 (the
        // constant-size path), E = 20 and E = 7 (the general path, partial lanes)
        // under Miri one case of each layout and lane width (it is a thousand times slower)
        let cases: &[(usize, usize, usize)] = if cfg!(miri) {
            &[(3, 5, 32), (2, 13, 7), (1, 1, 1)]
        } else {
            &[(3, 5, 32), (10, 16, 32), (4, 20, 20), (2, 13, 7), (3, 5, 20), (1, 1, 1)]
        };
        for &(n, k, e) in cases {
            let s = if cfg!(miri) { 65 } else { 70 }; // more than one task
            let q: Vec<f64> = noise(1, s * n * k).iter().map(|x| 3.0 * x).collect();
            let tq: Vec<f64> = noise(2, s * n * k).iter().map(|x| 3.0 * x).collect();
            let (w, tw) = (weights(10, s, n, e), weights(20, s, n, e));
            let av: Vec<u8> = noise(3, s * n * k).iter().enumerate().map(|(i, x)| u8::from(i % k == 0 || *x > -0.4)).collect();
            let mix = QMixWeights { w1: &w[0], b1: &w[1], w2: &w[2], b2: &w[3], embed: e };
            let tmix = QMixWeights { w1: &tw[0], b1: &tw[1], w2: &tw[2], b2: &tw[3], embed: e };
            let dims = Dims::new(s, n, k).unwrap();
            for (avail, dedup, beta) in [(None, false, 0.05), (Some(&av[..]), true, 5.0), (Some(&av[..]), false, 1e3)] {
                let (mut out, mut g) = (vec![0.0; s], vec![0i64; s * n]);
                qmix_subspace_target(&q, &tq, mix, tmix, avail, dims, beta, dedup, &mut out, &mut g).unwrap();
                let want = naive(&q, &tq, &w, &tw, avail, s, n, k, e, beta, dedup);
                for (i, (a, b)) in out.iter().zip(&want).enumerate() {
                    assert!((a - b).abs() <= 1e-11 * (1.0 + b.abs()), "n={n} K={k} E={e} state {i}: {a} vs {b}");
                }
            }
        }
    }

    #[test]
    fn infinite_greedy_utilities_are_computed_from_the_joint_action() {
        // a whole agent row of -inf (current side, target side), a target row that is -inf at
        // the greedy action only, and +inf: the plain computation (every entry's hidden layer
        // from its full utility vector, elu(-inf) = -1) is finite where the rank-one update
        // alone gives -inf - (-inf) = NaN. K = 5 and 20 (8- and 16-lane layouts), E = 32 and 7.
        for &(n, k, e) in &[(3, 5, 32), (4, 20, 7)] {
            let s = 6;
            let mut q: Vec<f64> = noise(41, s * n * k).iter().map(|x| 3.0 * x).collect();
            let mut tq: Vec<f64> = noise(42, s * n * k).iter().map(|x| 3.0 * x).collect();
            let (w, tw) = (weights(43, s, n, e), weights(44, s, n, e));
            let row = |state: usize, agent: usize| (state * n + agent) * k..(state * n + agent + 1) * k;
            q[row(0, 1)].fill(f64::NEG_INFINITY); // state 0: current side
            tq[row(1, 2)].fill(f64::NEG_INFINITY); // state 1: target side
            q[row(2, 0)].fill(f64::NEG_INFINITY); // state 2: both sides, two agents
            tq[row(2, 1)].fill(f64::NEG_INFINITY);
            let greedy_of = |qs: &[f64]| (0..k).fold(0, |b, kk| if qs[kk] > qs[b] { kk } else { b });
            let g3 = greedy_of(&q[row(3, 0)]);
            tq[row(3, 0).start + g3] = f64::NEG_INFINITY; // state 3: target -inf at the greedy action only
            let g4 = greedy_of(&q[row(4, 1)]);
            tq[row(4, 1).start + g4] = f64::INFINITY; // state 4: +inf at the greedy action, target side
            let mix = QMixWeights { w1: &w[0], b1: &w[1], w2: &w[2], b2: &w[3], embed: e };
            let tmix = QMixWeights { w1: &tw[0], b1: &tw[1], w2: &tw[2], b2: &tw[3], embed: e };
            let dims = Dims::new(s, n, k).unwrap();
            for (dedup, beta) in [(false, 0.05), (true, 5.0)] {
                let (mut out, mut g) = (vec![0.0; s], vec![0i64; s * n]);
                qmix_subspace_target(&q, &tq, mix, tmix, None, dims, beta, dedup, &mut out, &mut g).unwrap();
                let want = naive(&q, &tq, &w, &tw, None, s, n, k, e, beta, dedup);
                for (i, (a, b)) in out.iter().zip(&want).enumerate() {
                    // states 0-3 are finite (elu(-inf) = -1); state 4's greedy target is +inf
                    assert_eq!(b.is_finite(), i != 4, "the plain computation, state {i}: {b}");
                    assert!(a == b || (a - b).abs() <= 1e-11 * (1.0 + b.abs()), "n={n} K={k} E={e} state {i}: {a} vs {b}");
                }
                // f32 takes the packed path where the CPU has AVX-512: same cases, same rule
                let f = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
                let (q32, tq32, w32, tw32) = (f(&q), f(&tq), w.clone().map(|v| f(&v)), tw.clone().map(|v| f(&v)));
                let mix32 = QMixWeights { w1: &w32[0], b1: &w32[1], w2: &w32[2], b2: &w32[3], embed: e };
                let tmix32 = QMixWeights { w1: &tw32[0], b1: &tw32[1], w2: &tw32[2], b2: &tw32[3], embed: e };
                let (mut out32, mut g32) = (vec![0f32; s], vec![0i64; s * n]);
                qmix_subspace_target(&q32, &tq32, mix32, tmix32, None, dims, beta, dedup, &mut out32, &mut g32).unwrap();
                // (not state 4: a weight that underflows to 0 in f32 times a value of +inf is NaN,
                // in torch as here)
                for (i, (a, b)) in out32.iter().zip(&want).enumerate().filter(|(i, _)| *i != 4) {
                    assert!(
                        *a as f64 == *b || (*a as f64 - b).abs() <= 1e-4 * (1.0 + b.abs()),
                        "f32 n={n} K={k} E={e} state {i}: {a} vs {b}"
                    );
                }
            }
        }
    }

    #[test]
    #[cfg_attr(
        miri,
        ignore = "did not finish in 75 s under Miri; tasks::tests run the same task split on the pool, shared and on the calling thread there"
    )]
    fn same_bits_on_any_thread_count_and_nan_stays_in_its_state() {
        // still three tasks under Miri, of smaller states
        let (s, n, k, e) = if cfg!(miri) { (130, 3, 5, 32) } else { (300, 10, 16, 32) };
        let mut q: Vec<f32> = noise(5, s * n * k).iter().map(|&x| x as f32).collect();
        q[7 * n * k + 3] = f32::NAN; // state 7 only
        let w: Vec<Vec<f32>> = weights(30, s, n, e).iter().map(|v| v.iter().map(|&x| x as f32).collect()).collect();
        let mix = QMixWeights { w1: &w[0], b1: &w[1], w2: &w[2], b2: &w[3], embed: e };
        let dims = Dims::new(s, n, k).unwrap();
        let bits = |threads: usize, shared: bool| {
            let pool = std::sync::Arc::new(rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap());
            let (mut out, mut g) = (vec![0f32; s], vec![0i64; s * n]);
            let job = || qmix_subspace_target(&q, &q, mix, mix, None, dims, 0.5, false, &mut out, &mut g);
            if shared { crate::tasks::sharing_with(&pool, job) } else { pool.install(job) }.unwrap();
            out.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
        };
        let one = bits(1, false);
        for (threads, shared) in [(2, false), (3, false), (2, true), (3, true)] {
            assert_eq!(one, bits(threads, shared), "{threads} threads, shared: {shared}");
        }
        let one: Vec<f32> = one.into_iter().map(f32::from_bits).collect();
        for (i, v) in one.iter().enumerate() {
            assert_eq!(v.is_nan(), i == 7, "state {i}: {v}");
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn packed_avx512_path_gives_the_portable_bits() {
        if !crate::real::has_avx512() {
            return; // the packed path never runs on this CPU
        }
        // n up to MAX_AGENTS (two permute registers), K below and above 8 and 16, E = 32 and not
        for &(n, k, e) in &[(3, 5, 32), (10, 16, 32), (27, 10, 32), (32, 3, 20), (4, 20, 7), (1, 1, 1)] {
            let s = 20;
            let f = |v: Vec<f64>| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
            let mut q = f(noise(11, s * n * k).iter().map(|x| 3.0 * x).collect());
            let tq = f(noise(12, s * n * k).iter().map(|x| 3.0 * x).collect());
            // a NaN (state 1), a tie (state 2), -inf utilities (state 3), an infinite one (state 4)
            let at = |state: usize, i: usize| (state * n * k + i).min(s * n * k - 1);
            q[at(1, k / 2)] = f32::NAN;
            q[at(2, 1)] = q[at(2, 0)];
            q[at(3, 0)] = f32::NEG_INFINITY;
            q[at(4, k - 1)] = f32::INFINITY;
            let (w, tw) = (weights(13, s, n, e).map(f), weights(17, s, n, e).map(f));
            let av: Vec<u8> = noise(21, s * n * k).iter().enumerate().map(|(i, &x)| u8::from(i % k == 0 || x > -0.4)).collect();
            let mix = QMixWeights { w1: &w[0], b1: &w[1], w2: &w[2], b2: &w[3], embed: e };
            let tmix = QMixWeights { w1: &tw[0], b1: &tw[1], w2: &tw[2], b2: &tw[3], embed: e };
            for (avail, dedup) in [(None, false), (Some(&av[..]), true), (Some(&av[..]), false)] {
                let args = FusedArgs {
                    agent_qs: &q,
                    target_agent_qs: &tq,
                    mix,
                    target_mix: tmix,
                    avail,
                    dims: Dims::new(s, n, k).unwrap(),
                    beta: 0.7,
                    dedup,
                };
                let (mut packed, mut portable) = (vec![0f32; s], vec![0f32; s]);
                let (mut g1, mut g2) = (vec![0i64; s * n], vec![0i64; s * n]);
                // SAFETY: AVX-512 checked above; n <= MAX_AGENTS.
                unsafe { fused_task_packed(&args, 0, &mut packed, &mut g1) };
                fused_task_dyn(&args, 0, &mut portable, &mut g2);
                // NaN payloads may differ between paths; compare NaN-ness there, bits elsewhere
                let bits = |v: &[f32]| v.iter().map(|x| if x.is_nan() { u32::MAX } else { x.to_bits() }).collect::<Vec<_>>();
                assert_eq!(bits(&packed), bits(&portable), "n={n} K={k} E={e} dedup={dedup} avail={}", avail.is_some());
                assert_eq!(g1, g2);
            }
        }
    }

    #[test]
    fn entries_count_what_subspace_counts_counts() {
        let (n, k) = (4, 6);
        for (seed, dedup) in [(1u64, false), (2, true), (3, false)] {
            let av: Vec<u8> = noise(seed, n * k).iter().enumerate().map(|(i, &x)| u8::from(i % k == 1 || x > 0.0)).collect();
            let q = noise(seed + 10, n * k);
            let mut g = vec![0usize; n];
            crate::subspace::greedy_of_state(&q, Some(&av), k, &mut g);
            for avail in [None, Some(&av[..])] {
                let mut e = Entries::new(n, k, true);
                e.fill(&g, k, avail, dedup);
                let want: Vec<usize> = (0..n * k).filter(|&i| i % k != g[i / k] && counts(avail, &g, i / k, i % k, k, dedup)).collect();
                assert_eq!(&e.flat[..e.len], &want[..]);
                let copies = (0..n).filter(|&a| counts(avail, &g, a, g[a], k, dedup)).count();
                assert_eq!(e.greedy_copies, copies);
            }
        }
    }

    #[test]
    fn short_buffers_are_errors_not_panics() {
        let (q, w1, b1, w2, b2) = case();
        let mix = QMixWeights { w1: &w1[..1], b1: &b1, w2: &w2, b2: &b2, embed: 1 };
        let (mut out, mut g) = ([0.0], [0i64; 2]);
        let err = qmix_subspace_target(&q, &q, mix, mix, None, Dims::new(1, 2, 2).unwrap(), 1.0, false, &mut out, &mut g);
        assert!(matches!(err, Err(KernelError::Shape(m)) if m.contains("mix.w1")));
    }
}
