//! jax.random's streams with partitionable threefry (`jax_threefry_partitionable = True`, the
//! default since jax 0.5), so that a seed gives the draws JAX-based environments make.
//!
//! ```text
//! threefry2x32(k, x)       Salmon et al.'s Threefry-2x32, 20 rounds (Random123; jax's prng.py)
//! PRNGKey(seed)            (0, seed) for a seed in [0, 2^32): what jax 0.10 makes of it without x64
//! split(key, n)[i]         threefry2x32(key, (hi(i), lo(i)))             i: the 64-bit element index
//! bits(key, shape)[i]      x0 ^ x1 of threefry2x32(key, (hi(i), lo(i)))  i: flat row-major index
//! uniform(key)[i]          f = f32::from_bits(bits >> 9 | 0x3F80_0000) − 1   in [0, 1)
//!                          max(lo, fma(f, hi − lo, lo))       float32: XLA on CPU contracts it
//! choice(key, a, p)        c = cumsum(p) (sequential f32), r = c[−1]·(1 − uniform(key)),
//!                          the first i with r <= c[i] (jnp.searchsorted side "left")
//! categorical(key, l)      argmax_i(l_i + gumbel_i), gumbel = −ln(−ln(uniform(key, tiny, 1)))
//! ```
//!
//! Everything is integer arithmetic on u32 or correctly rounded float32 (`+ − × /`, fused
//! multiply-add where XLA's CPU compiler contracts one), so the results are jax's bit for bit,
//! except `categorical`: XLA's `log` is its own approximation,
//! so a Gumbel draw may differ from jax's in its last bits, and the argmax only where two
//! perturbed logits are that close.

/// A jax.random key: the two uint32 words of `jax.random.PRNGKey(seed)` (raw, legacy keys).
pub type Key = [u32; 2];

/// Threefry's rotation constants, rounds 0–3 and 4–7 of every 8.
const ROTATIONS: [[u32; 4]; 2] = [[13, 15, 26, 6], [17, 29, 16, 24]];
/// The key-schedule parity constant of Threefry.
const PARITY: u32 = 0x1BD1_1BDA;

/// Threefry-2x32 with 20 rounds of the two words `count` under `key` (jax's `threefry2x32_p`).
#[inline(always)]
pub fn threefry2x32(key: Key, count: [u32; 2]) -> [u32; 2] {
    let ks = [key[0], key[1], key[0] ^ key[1] ^ PARITY];
    let (mut x0, mut x1) = (count[0].wrapping_add(ks[0]), count[1].wrapping_add(ks[1]));
    for block in 0..5u32 {
        for &r in &ROTATIONS[(block % 2) as usize] {
            x0 = x0.wrapping_add(x1);
            x1 = x1.rotate_left(r) ^ x0;
        }
        // key injection after every 4 rounds: words (b+1) mod 3 and (b+2) mod 3, plus b+1
        let b = block as usize;
        x0 = x0.wrapping_add(ks[(b + 1) % 3]);
        x1 = x1.wrapping_add(ks[(b + 2) % 3]).wrapping_add(block + 1);
    }
    [x0, x1]
}

/// The threefry counter of element `index`: its 64-bit index as (high word, low word).
#[inline(always)]
fn counter(index: u64) -> [u32; 2] {
    [(index >> 32) as u32, index as u32]
}

/// `jax.random.PRNGKey(seed)` of a Python int seed in [0, 2^32) with x64 off (jax's default):
/// the high word is the seed shifted right by 32 bits of a 32-bit integer, which XLA makes 0, the
/// low word the seed's bits (jax 0.10 gives (0, 4294967295) for 2^32 − 1).
pub fn prng_key(seed: u32) -> Key {
    [0, seed]
}

/// Key `index` of `jax.random.split(key, num)` (any num > index): partitionable threefry hashes
/// the index under `key`.
#[inline(always)]
pub fn split_nth(key: Key, index: u64) -> Key {
    threefry2x32(key, counter(index))
}

/// `jax.random.split(key, N)`, all N keys.
#[inline(always)]
pub fn split<const N: usize>(key: Key) -> [Key; N] {
    std::array::from_fn(|i| split_nth(key, i as u64))
}

/// Element `index` (flat, row-major) of `jax.random.bits(key, shape, uint32)`.
#[inline(always)]
pub fn bits32(key: Key, index: u64) -> u32 {
    let [x0, x1] = threefry2x32(key, counter(index));
    x0 ^ x1
}

/// Element `index` of `jax.random.uniform(key, shape)`: a float32 in [0, 1) from the top 23 of
/// its 32 bits.
#[inline(always)]
pub fn unit_uniform(key: Key, index: u64) -> f32 {
    f32::from_bits(bits32(key, index) >> 9 | 0x3F80_0000) - 1.0
}

/// Element `index` of `jax.random.uniform(key, shape, float32, minval, maxval)`:
/// max(minval, u·(maxval − minval) + minval) in float32, the multiply-add fused as XLA's CPU
/// compiler fuses it (one rounding; jax 0.10's draws differ from the twice-rounded value).
#[inline(always)]
pub fn uniform(key: Key, index: u64, minval: f32, maxval: f32) -> f32 {
    let u = unit_uniform(key, index);
    let scaled = u.mul_add(maxval - minval, minval);
    // lax.max: the larger, and NaN if either is NaN
    if scaled.is_nan() || minval.is_nan() {
        f32::NAN
    } else {
        scaled.max(minval)
    }
}

/// `jax.random.choice(key, n, shape=(), replace=True, p=p)` as an index into the n = p.len()
/// candidates: c = cumsum(p) summed left to right in float32, r = c[n−1]·(1 − uniform(key)),
/// then jnp.searchsorted(c, r) (side "left", jax's default "scan" method: a binary search of
/// ceil(log2(n + 1)) halvings, which returns the first i with r <= c[i] on a sorted c and n
/// when r > every c[i]). Returns n for an empty p; NaN weights give what jax's comparisons give
/// (jax's sort order puts NaN last).
pub fn choice_index(key: Key, p: &[f32], cumsum: &mut Vec<f32>) -> usize {
    cumsum.clear();
    let mut total = 0.0f32;
    for &w in p {
        total += w;
        cumsum.push(total);
    }
    let n = p.len();
    if n == 0 {
        return 0;
    }
    let r = cumsum[n - 1] * (1.0 - unit_uniform(key, 0));
    searchsorted_left(cumsum, r)
}

/// jax's `_sort_le_comparator(x, y)`: x <= y in the total order of jnp.sort (NaN after +inf).
fn sort_le(x: f32, y: f32) -> bool {
    match (x.is_nan(), y.is_nan()) {
        (false, false) => x <= y,
        (_, true) => true,
        (true, false) => false,
    }
}

/// `jnp.searchsorted(sorted, query, side="left", method="scan")`, jax's loop as written:
/// (low, high) = (0, n), ceil(log2(n + 1)) times mid = (low + high) / 2 and
/// (low, high) = (low, mid) if query <= sorted[mid] else (mid, high); the answer is high.
fn searchsorted_left(sorted: &[f32], query: f32) -> usize {
    let n = sorted.len();
    let levels = usize::BITS - n.leading_zeros(); // ceil(log2(n + 1))
    let (mut low, mut high) = (0usize, n);
    for _ in 0..levels {
        let mid = (low + high) / 2;
        // jnp indexing clamps: mid <= n - 1 whenever low < high, and mid = n only once
        // low = high = n, where either branch keeps high = n
        let value = sorted[mid.min(n - 1)];
        if sort_le(query, value) {
            high = mid;
        } else {
            low = mid;
        }
    }
    high
}

/// `jax.random.categorical(key, logits)` over one row of logits: the argmax (first on ties) of
/// logits_i + g_i, g_i = −ln(−ln(u_i)), u_i element i of uniform(key, (n,), tiny, 1). See the
/// module docs: ln is Rust's, not XLA's, so this equals jax's draw except on near-ties.
pub fn categorical(key: Key, logits: &[f32]) -> usize {
    let mut best = (0usize, f32::NEG_INFINITY);
    for (i, &l) in logits.iter().enumerate() {
        let u = uniform(key, i as u64, f32::MIN_POSITIVE, 1.0);
        let g = -(-u.ln()).ln();
        let v = l + g;
        // jnp.argmax: the first maximum; NaN counts as the maximum
        if v > best.1 || (v.is_nan() && !best.1.is_nan()) {
            best = (i, v);
        }
    }
    best.0
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Threefry-2x32-20's known-answer vectors (Random123's kat_vectors, also jax's
    /// random_test.py testThreefry2x32).
    #[test]
    fn threefry_known_answers() {
        assert_eq!(threefry2x32([0, 0], [0, 0]), [0x6b20_0159, 0x99ba_4efe]);
        assert_eq!(threefry2x32([u32::MAX, u32::MAX], [u32::MAX, u32::MAX]), [0x1cb9_96fc, 0xbb00_2be7]);
        assert_eq!(threefry2x32([0x1319_8a2e, 0x0370_7344], [0x243f_6a88, 0x85a3_08d3]), [0xc492_3a9c, 0x483d_f7a0]);
    }

    #[test]
    fn split_and_bits_hash_the_index_under_the_key() {
        let key = prng_key(4711);
        assert_eq!(key, [0, 4711]);
        assert_eq!(prng_key(u32::MAX), [0, u32::MAX]);
        // jax 0.10: jax.random.split(jax.random.PRNGKey(4711), 3)
        assert_eq!(split::<3>(key), [[524379196, 1240349730], [2074828775, 1047048718], [3254895040, 1759381960]]);
        let [a, b, c] = split::<3>(key);
        assert_eq!(a, threefry2x32(key, [0, 0]));
        assert_eq!(b, threefry2x32(key, [0, 1]));
        assert_eq!(c, threefry2x32(key, [0, 2]));
        assert_eq!(split_nth(key, 1 << 32), threefry2x32(key, [1, 0]));
        let [x0, x1] = threefry2x32(key, [0, 5]);
        assert_eq!(bits32(key, 5), x0 ^ x1);
    }

    #[test]
    fn uniform_takes_the_top_23_bits_as_the_mantissa() {
        // all ones -> 1 + (2^23 − 1)/2^23 − 1 = 1 − 2^−23; zero -> 0; by hand for one key
        assert_eq!(f32::from_bits(u32::MAX >> 9 | 0x3F80_0000) - 1.0, 1.0 - f32::EPSILON);
        let key = [7, 9];
        let bits = bits32(key, 3);
        let expected = (bits >> 9) as f32 / (1u32 << 23) as f32;
        assert_eq!(unit_uniform(key, 3), expected);
        let u = unit_uniform(key, 3);
        // one rounding of u·4 − 2, done here in float64 (exact: u has 24 bits)
        assert_eq!(uniform(key, 3, -2.0, 2.0), ((u as f64 * 4.0 - 2.0) as f32).max(-2.0));
        // jax 0.10 (CPU) on key (0, 0), element 0 of uniform((3, 2), -2, 2): 1.790668
        assert_eq!(uniform([0, 0], 0, -2.0, 2.0), 1.790668);
        assert!((0.0..1.0).contains(&u));
    }

    #[test]
    fn searchsorted_is_the_first_upper_bound() {
        let c = [0.0, 0.5, 0.5, 1.0];
        for (q, want) in [(0.0, 0), (0.25, 1), (0.5, 1), (0.75, 3), (1.0, 3), (1.5, 4), (-1.0, 0)] {
            assert_eq!(searchsorted_left(&c, q), want, "query {q}");
        }
        assert_eq!(searchsorted_left(&[1.0], 0.5), 0);
        assert_eq!(searchsorted_left(&[1.0], 2.0), 1);
        assert_eq!(searchsorted_left(&[0.2, 0.4, 0.6, 0.8, 1.0], f32::NAN), 5);
    }

    #[test]
    fn choice_never_picks_a_zero_weight() {
        let mut scratch = Vec::new();
        let p = [0.0, 0.5, 0.0, 0.5, 0.0];
        let mut seen = [0usize; 5];
        for seed in 0..200 {
            seen[choice_index(prng_key(seed), &p, &mut scratch)] += 1;
        }
        assert_eq!((seen[0], seen[2], seen[4]), (0, 0, 0), "{seen:?}");
        assert!(seen[1] > 60 && seen[3] > 60, "{seen:?}");
        // by hand: r = 1·(1 − u) against c = (0, .5, .5, 1, 1)
        let key = prng_key(3);
        let r = 1.0 - unit_uniform(key, 0);
        assert_eq!(choice_index(key, &p, &mut scratch), if r <= 0.5 { 1 } else { 3 });
    }

    #[test]
    fn categorical_follows_the_logits() {
        let logits = [0.0, 30.0, 0.0];
        assert!((0..50).all(|s| categorical(prng_key(s), &logits) == 1));
        let even = [0.0f32; 4];
        let mut seen = [0usize; 4];
        for s in 0..400 {
            seen[categorical(prng_key(s), &even)] += 1;
        }
        assert!(seen.iter().all(|&c| c > 60), "{seen:?}");
    }
}
