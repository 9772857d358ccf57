//! AVX-512 evaluation of the subspace Q_tot for f32 with the entries of all agents packed side
//! by side, 16 per vector, whatever agent they belong to.
//!
//! Entry i of a state (agent a_i, action k_i) has the hidden layer h + delta_i·w1[a_i, :]
//! (`qmix.rs`). The portable lane layout puts the K actions of one agent in the lanes, so lanes
//! idle when K is not a multiple of the vector width or actions are unavailable (5 of 16 lanes
//! busy at K = 5). Here every lane holds a counted entry: for each hidden unit j a permute
//! (`vpermt2ps`) picks w1[a_i, j] for every lane from the transposed row w1ᵀ[j, :]
//! (n <= [`MAX_AGENTS`]). 2^k of the exp is a `vscalefps`.
//!
//! The arithmetic of every entry is that of `qmix::agent_values_by_lanes`, step for step:
//! out_i = b2 + sum_j elu(fma(delta_i, w1[a_i, j], h_j))·w2_j, j in order, one fused multiply-add
//! per term, elu as `real::elu_fast`; so this path gives the same bits as the portable one.

#![cfg(target_arch = "x86_64")]

use std::arch::x86_64::*;

/// Agents the permute can select from (two 16-lane registers per hidden unit).
pub(crate) const MAX_AGENTS: usize = 32;

/// Entries per vector.
pub(crate) const WIDTH: usize = 16;

/// `real::elu_fast` for f32 on 16 lanes, operation for operation (see `Real::exp_clamped`):
/// max(x, exp(min(x, 0)) - 1) with the exp's input clamped at -87, a Cody-Waite reduction, the
/// same degree-5 polynomial, and 2^k applied by `vscalefps` (exact, as the product with the
/// constructed power of two: k is in [-126, 0]).
#[inline]
#[target_feature(enable = "avx512f")]
fn elu16(x: __m512) -> __m512 {
    const LOWEST: f32 = -87.0;
    const SHIFT: f32 = 12_582_912.0;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    const C: [f32; 5] = [0.999_999_7, 0.499_991_5, 0.166_676_36, 0.041_897_93, 0.008_290_315];
    // min_ps(a, b) = a < b ? a : b and max_ps(a, b) = a > b ? a : b: the operand order below
    // reproduces the scalar selects exactly, NaN included (a NaN x comes out of both as x).
    let neg = _mm512_min_ps(_mm512_setzero_ps(), x); // x > 0 ? 0 : x
    let xc = _mm512_max_ps(_mm512_set1_ps(LOWEST), neg); // neg < LOWEST ? LOWEST : neg
    let t = _mm512_fmadd_ps(xc, _mm512_set1_ps(std::f32::consts::LOG2_E), _mm512_set1_ps(SHIFT));
    let k = _mm512_sub_ps(t, _mm512_set1_ps(SHIFT));
    let r = _mm512_fnmadd_ps(k, _mm512_set1_ps(LN2_LO), _mm512_fnmadd_ps(k, _mm512_set1_ps(LN2_HI), xc));
    let mut p = _mm512_set1_ps(C[4]);
    for &c in C[..4].iter().rev() {
        p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(c));
    }
    let p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.0));
    let e = _mm512_sub_ps(_mm512_scalef_ps(p, k), _mm512_set1_ps(1.0));
    _mm512_max_ps(x, e) // x > e ? x : e
}

/// Q_tot of packed entries: `out[i] = b2 + sum_j elu(fma(deltas[i], w1t[j, agents[i]], h[j]))·w2[j]`.
///
/// Shapes: h, w2 (E); w1t (E, MAX_AGENTS) row-major, column a = w1[a, :] (columns >= n unused);
/// deltas, agents, out: the same length, a multiple of [`WIDTH`] (pad with delta 0, agent 0:
/// padded results are numbers, to be dropped). Agents must be < MAX_AGENTS; the permute only
/// reads the low 5 bits of an index, so a larger one selects a wrong column, never memory.
///
/// # Safety
/// The CPU must support AVX-512F.
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn packed_values(h: &[f32], w1t: &[f32], w2: &[f32], b2: f32, deltas: &[f32], agents: &[i32], out: &mut [f32]) {
    let e = h.len().min(w2.len()).min(w1t.len() / MAX_AGENTS);
    let vectors = deltas.len().min(agents.len()).min(out.len()) / WIDTH;
    let (h, w2, w1t) = (&h[..e], &w2[..e], &w1t[..e * MAX_AGENTS]);
    for v in 0..vectors {
        let lanes = v * WIDTH..(v + 1) * WIDTH;
        // SAFETY: each of the three slices below has exactly WIDTH elements.
        let d = unsafe { _mm512_loadu_ps(deltas[lanes.clone()].as_ptr()) };
        let idx = unsafe { _mm512_loadu_si512(agents[lanes.clone()].as_ptr().cast()) };
        let mut acc = _mm512_setzero_ps();
        for ((row, &hj), &vj) in w1t.chunks_exact(MAX_AGENTS).zip(h).zip(w2) {
            let (lo, hi) = row.split_at(WIDTH);
            // SAFETY: `lo` and `hi` have WIDTH elements each (MAX_AGENTS = 2·WIDTH).
            let (lo, hi) = unsafe { (_mm512_loadu_ps(lo.as_ptr()), _mm512_loadu_ps(hi.as_ptr())) };
            let w = _mm512_permutex2var_ps(lo, idx, hi);
            let x = _mm512_fmadd_ps(d, w, _mm512_set1_ps(hj));
            acc = _mm512_fmadd_ps(elu16(x), _mm512_set1_ps(vj), acc);
        }
        let result = _mm512_add_ps(acc, _mm512_set1_ps(b2));
        // SAFETY: `out[lanes]` has WIDTH elements.
        unsafe { _mm512_storeu_ps(out[lanes].as_mut_ptr(), result) };
    }
}

/// The mask of the 16 bools at `flags[..16]` (bit l set iff flags[l]).
#[inline]
#[target_feature(enable = "avx512f")]
fn mask16(flags: &[bool]) -> __mmask16 {
    let flags = &flags[..WIDTH];
    // SAFETY: 16 bytes are read, and `flags` has 16; bool is one byte, 0 or 1.
    let bytes = unsafe { _mm_loadu_si128(flags.as_ptr().cast()) };
    let lanes = _mm512_cvtepu8_epi32(bytes);
    _mm512_test_epi32_mask(lanes, lanes)
}

/// Packs the counted entries of one state, in order: for each flat entry i = a·K + k with
/// `counted[i]`, deltas[l] = q[i] - qg[a] and agents[l] = a (= agent_of[i]); then pads with
/// (0, 0) to a multiple of WIDTH. Returns the number of counted entries.
///
/// Shapes: q (n·K); counted and agent_of padded to a multiple of WIDTH (counted false in the
/// padding); qg (MAX_AGENTS), q at each agent's greedy action; deltas and agents at least
/// counted.len() + WIDTH long (each step stores a full vector). Returns 0 and writes nothing if
/// a length is short.
///
/// # Safety
/// The CPU must support AVX-512F.
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn pack_entries(
    q: &[f32],
    qg: &[f32; MAX_AGENTS],
    counted: &[bool],
    agent_of: &[i32],
    deltas: &mut [f32],
    agents: &mut [i32],
) -> usize {
    let chunks = counted.len() / WIDTH;
    if !counted.len().is_multiple_of(WIDTH)
        || agent_of.len() < counted.len()
        || deltas.len() < counted.len() + WIDTH
        || agents.len() < counted.len() + WIDTH
    {
        return 0;
    }
    // SAFETY: qg has 2·WIDTH elements.
    let (qg_lo, qg_hi) = unsafe { (_mm512_loadu_ps(qg.as_ptr()), _mm512_loadu_ps(qg[WIDTH..].as_ptr())) };
    let mut len = 0;
    for c in 0..chunks {
        let flat = c * WIDTH;
        // lanes past the end of q are never counted: the masked load reads only counted lanes
        let m = mask16(&counted[flat..]) & (((1u32 << (q.len().saturating_sub(flat)).min(WIDTH)) - 1) as __mmask16);
        // SAFETY: flat < counted.len() <= agent_of.len(), 16 elements of agent_of follow; the
        // masked load touches only lanes flat + l < q.len().
        let (ag, qv) = unsafe { (_mm512_loadu_si512(agent_of[flat..].as_ptr().cast()), _mm512_maskz_loadu_ps(m, q.as_ptr().add(flat))) };
        let d = _mm512_sub_ps(qv, _mm512_permutex2var_ps(qg_lo, ag, qg_hi));
        // SAFETY: len <= flat, so len + WIDTH <= counted.len() + WIDTH <= both lengths.
        unsafe {
            _mm512_storeu_ps(deltas[len..].as_mut_ptr(), _mm512_maskz_compress_ps(m, d));
            _mm512_storeu_si512(agents[len..].as_mut_ptr().cast(), _mm512_maskz_compress_epi32(m, ag));
        }
        len += m.count_ones() as usize;
    }
    let used = len.div_ceil(WIDTH) * WIDTH;
    deltas[len..used].fill(0.0);
    agents[len..used].fill(0);
    len
}

/// Greedy action of every agent of one state for K <= 16, as `qmix::greedy_branch_free`: the
/// first available NaN if there is one, else the first available action at the maximum.
/// Does nothing unless q holds n·K values with K <= WIDTH (and avail as many).
///
/// # Safety
/// The CPU must support AVX-512F.
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn greedy_actions16(q: &[f32], avail: Option<&[u8]>, k: usize, g: &mut [usize]) {
    if k == 0 || k > WIDTH || q.len() < g.len() * k || avail.is_some_and(|av| av.len() < g.len() * k) {
        return;
    }
    let row_mask = ((1u32 << k) - 1) as __mmask16;
    for (a, ga) in g.iter_mut().enumerate() {
        let ok = match avail {
            None => row_mask,
            Some(av) => {
                let mut bytes = [0u8; WIDTH];
                bytes[..k].copy_from_slice(&av[a * k..(a + 1) * k]);
                // SAFETY: `bytes` has 16 bytes.
                let lanes = _mm512_cvtepu8_epi32(unsafe { _mm_loadu_si128(bytes.as_ptr().cast()) });
                _mm512_test_epi32_mask(lanes, lanes)
            }
        };
        // SAFETY: the masked load reads only lanes l < k of agent a's row, inside q.
        let v = unsafe { _mm512_maskz_loadu_ps(ok, q.as_ptr().add(a * k)) };
        let nan = _mm512_mask_cmp_ps_mask::<_CMP_UNORD_Q>(ok, v, v);
        let hits = if nan != 0 {
            nan
        } else {
            let max = _mm512_mask_reduce_max_ps(ok, v);
            _mm512_mask_cmp_ps_mask::<_CMP_EQ_OQ>(ok, v, _mm512_set1_ps(max))
        };
        // every agent has an available action (validated), so a hit exists; 0 is a safe default
        *ga = if hits == 0 { 0 } else { hits.trailing_zeros() as usize };
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::real::elu_fast;

    #[test]
    fn same_bits_as_the_scalar_lane_arithmetic() {
        if !crate::real::has_avx512() {
            return; // nothing to compare on this CPU
        }
        let (n, e) = (27usize, 32usize);
        let mut seed = 1u64;
        let mut next = || {
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((seed >> 33) as f64 / (1u64 << 31) as f64 - 0.5) as f32 * 8.0
        };
        let h: Vec<f32> = (0..e).map(|_| next()).collect();
        let w2: Vec<f32> = (0..e).map(|_| next().abs()).collect();
        let w1: Vec<f32> = (0..n * e).map(|_| next().abs()).collect();
        let mut w1t = vec![0f32; e * MAX_AGENTS];
        for a in 0..n {
            for j in 0..e {
                w1t[j * MAX_AGENTS + a] = w1[a * e + j];
            }
        }
        let entries = 48;
        let mut deltas: Vec<f32> = (0..entries).map(|_| -next().abs() * 4.0).collect();
        deltas[5] = f32::NAN;
        deltas[6] = f32::NEG_INFINITY;
        deltas[7] = -1e30;
        let agents: Vec<i32> = (0..entries).map(|i| ((i * 7) % n) as i32).collect();
        let mut out = vec![0f32; entries];
        // SAFETY: AVX-512F checked above.
        unsafe { packed_values(&h, &w1t, &w2, 0.25, &deltas, &agents, &mut out) };
        for i in 0..entries {
            let a = agents[i] as usize;
            let mut acc = 0f32;
            for j in 0..e {
                acc = elu_fast(deltas[i].mul_add(w1[a * e + j], h[j])).mul_add(w2[j], acc);
            }
            let want = acc + 0.25;
            assert!(want.to_bits() == out[i].to_bits() || (want.is_nan() && out[i].is_nan()), "entry {i}: {} vs {want}", out[i]);
        }
    }
}
