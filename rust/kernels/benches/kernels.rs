//! Criterion benchmarks of the kernels (no Python in the loop), and the single-core exp limit.
//!
//!     cargo bench -p res_core_kernels --bench kernels            # everything
//!     cargo bench -p res_core_kernels --bench kernels -- exp     # the exp throughput only
//!     cargo bench -p res_core_kernels --bench kernels -- gru     # the GRU recurrence only
//!     cargo bench -p res_core_kernels --bench kernels -- drqn    # the DRQN: acting step, sequences
//!     cargo bench -p res_core_kernels --bench kernels -- particle  # the paper env's physics step
//!
//! Sizes as bench/ops.py: MPE (B=32, T=25, n=3, K=5, E=32) and SMAC-like (B=32, T=120, n=10,
//! K=16, E=32); each on 1 thread and on all cores, run the way the Python bindings run them:
//! on the calling thread alone, or shared with a pool of all cores (`tasks::sharing_with`).

use std::hint::black_box;
use std::sync::Arc;
use std::time::Duration;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use res_core_kernels::{
    discounted_returns, drqn_sequence_backward, drqn_sequence_forward, drqn_step, gru_backward, gru_forward, on_calling_thread,
    particle_step, qmix_subspace_target, softmax_value, tasks::sharing_with, td_lambda_targets, vdn_subspace_target, Dims, DrqnDims,
    DrqnParams, DrqnSaved, DrqnSequenceDims, GruDims, ParticleDims, ParticleOut, ParticleTables, QMixWeights, Real,
};

/// xorshift64*: deterministic inputs without a rand dependency.
struct Rng(u64);

impl Rng {
    fn uniform(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64
    }
    fn normal(&mut self) -> f64 {
        let (u, v) = (self.uniform().max(1e-300), self.uniform());
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    }
    fn vec<T: Real>(&mut self, len: usize, scale: f64, offset: f64) -> Vec<T> {
        (0..len).map(|_| T::of(offset + scale * self.normal())).collect()
    }
}

struct Problem<T> {
    dims: Dims,
    e: usize,
    q: Vec<T>,
    tq: Vec<T>,
    w: [Vec<T>; 4],
    tw: [Vec<T>; 4],
}

fn problem<T: Real>(states: usize, n: usize, k: usize, e: usize) -> Problem<T> {
    let mut rng = Rng(0x9E37_79B9_7F4A_7C15);
    let weights = |rng: &mut Rng| {
        let w1: Vec<T> = rng.vec::<T>(states * n * e, 0.3, 0.0).into_iter().map(|x| x.abs()).collect();
        let w2: Vec<T> = rng.vec::<T>(states * e, 0.3, 0.0).into_iter().map(|x| x.abs()).collect();
        [w1, rng.vec(states * e, 0.3, 0.0), w2, rng.vec(states, 0.3, 0.0)]
    };
    let w = weights(&mut rng);
    let tw = weights(&mut rng);
    Problem {
        dims: Dims::new(states, n, k).unwrap(),
        e,
        q: rng.vec(states * n * k, 1.0, 0.0),
        tq: rng.vec(states * n * k, 1.0, 0.0),
        w,
        tw,
    }
}

fn mix<'a, T>(w: &'a [Vec<T>; 4], e: usize) -> QMixWeights<'a, T> {
    QMixWeights { w1: &w[0], b1: &w[1], w2: &w[2], b2: &w[3], embed: e }
}

/// "t1" (the calling thread) and "t{cores}" (shared with a pool of all cores), as the bindings run.
struct Threads {
    name: String,
    pool: Option<Arc<rayon::ThreadPool>>,
}

impl Threads {
    fn run<R: Send>(&self, job: impl FnOnce() -> R + Send) -> R {
        match &self.pool {
            None => on_calling_thread(job),
            Some(pool) => sharing_with(pool, job),
        }
    }
}

fn pools() -> Vec<Threads> {
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let mut all = vec![Threads { name: "t1".into(), pool: None }];
    if cores > 1 {
        let pool = Arc::new(rayon::ThreadPoolBuilder::new().num_threads(cores).build().unwrap());
        all.push(Threads { name: format!("t{cores}"), pool: Some(pool) });
    }
    all
}

fn bench_qmix<T: Real>(c: &mut Criterion, dtype: &str) {
    let mut g = c.benchmark_group(format!("qmix_subspace_target_{dtype}"));
    g.measurement_time(Duration::from_secs(3)).warm_up_time(Duration::from_millis(500)).sample_size(30);
    for (name, states, n, k) in [("mpe", 800, 3, 5), ("smac", 3840, 10, 16)] {
        let p = problem::<T>(states, n, k, 32);
        // elu evaluations the kernel must do: 2 networks x (n(K-1) + 1) joint actions x E
        g.throughput(Throughput::Elements((2 * (n * (k - 1) + 1) * 32 * states) as u64));
        let (mut out, mut greedy) = (vec![T::zero(); states], vec![0i64; states * n]);
        for threads in pools() {
            g.bench_function(BenchmarkId::new(name, &threads.name), |b| {
                b.iter(|| {
                    threads.run(|| {
                        qmix_subspace_target(&p.q, &p.tq, mix(&p.w, p.e), mix(&p.tw, p.e), None, p.dims, 0.05, false, &mut out, &mut greedy)
                            .unwrap()
                    })
                })
            });
        }
    }
    g.finish();
}

fn bench_small_ops(c: &mut Criterion) {
    let mut g = c.benchmark_group("ops_f32_smac");
    g.measurement_time(Duration::from_secs(2)).warm_up_time(Duration::from_millis(300)).sample_size(20);
    let (states, n, k) = (3840, 10, 16);
    let p = problem::<f32>(states, n, k, 32);
    let (mut out, mut greedy) = (vec![0f32; states], vec![0i64; states * n]);
    let mut rng = Rng(7);
    let (b, t) = (32, 120);
    let rewards: Vec<f32> = rng.vec(b * t, 1.0, 0.0);
    let mask = vec![1f32; b * t];
    let qs: Vec<f32> = rng.vec(b * (t + 1), 1.0, 0.0);
    let mut ret = vec![0f32; b * t];
    for threads in pools() {
        g.bench_function(BenchmarkId::new("vdn_subspace_target", &threads.name), |bch| {
            bch.iter(|| threads.run(|| vdn_subspace_target(&p.q, &p.tq, None, p.dims, 0.05, false, &mut out, &mut greedy).unwrap()))
        });
        g.bench_function(BenchmarkId::new("softmax_value", &threads.name), |bch| {
            bch.iter(|| threads.run(|| softmax_value(&p.q, &p.tq, None, states, n * k, 0.05, &mut out).unwrap()))
        });
        g.bench_function(BenchmarkId::new("discounted_returns_32x120", &threads.name), |bch| {
            bch.iter(|| threads.run(|| discounted_returns(&rewards, &mask, b, t, 0.99, &mut ret).unwrap()))
        });
        g.bench_function(BenchmarkId::new("td_lambda_targets_32x120", &threads.name), |bch| {
            bch.iter(|| threads.run(|| td_lambda_targets(&rewards, &mask, &mask, &qs, b, t + 1, 1, 0.99, 0.8, &mut ret).unwrap()))
        });
    }
    g.finish();
}

/// The exp limit: exp over a cache-resident contiguous array of 16384 values in [-10, 0], one
/// thread: libm's scalar exp, and res_core's branch-free exp in a loop compiled for AVX-512
/// (AVX2 when absent). Elements/s is the throughput the fused kernel's elu is compared against.
fn bench_exp(c: &mut Criterion) {
    let mut g = c.benchmark_group("exp_16k");
    g.measurement_time(Duration::from_secs(2)).warm_up_time(Duration::from_millis(300)).sample_size(30);
    const N: usize = 1 << 14;
    g.throughput(Throughput::Elements(N as u64));
    let mut rng = Rng(3);
    let x32: Vec<f32> = (0..N).map(|_| -10.0 * rng.uniform() as f32).collect();
    let x64: Vec<f64> = (0..N).map(|_| -10.0 * rng.uniform()).collect();
    let (mut y32, mut y64) = (vec![0f32; N], vec![0f64; N]);
    g.bench_function("libm_f32", |b| b.iter(|| y32.iter_mut().zip(&x32).for_each(|(y, &x)| *y = black_box(x).exp())));
    g.bench_function("libm_f64", |b| b.iter(|| y64.iter_mut().zip(&x64).for_each(|(y, &x)| *y = black_box(x).exp())));
    g.bench_function("res_core_f32", |b| b.iter(|| simd::exp_array(black_box(&x32), &mut y32)));
    g.bench_function("res_core_f64", |b| b.iter(|| simd::exp_array(black_box(&x64), &mut y64)));
    g.finish();
}

mod simd {
    use res_core_kernels::Real;

    #[inline(always)]
    fn body<T: Real>(x: &[T], y: &mut [T]) {
        for (y, &x) in y.iter_mut().zip(x) {
            *y = T::exp_nonpositive(x);
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512dq,avx512vl,avx2")]
    unsafe fn avx512<T: Real>(x: &[T], y: &mut [T]) {
        body(x, y)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn avx2<T: Real>(x: &[T], y: &mut [T]) {
        body(x, y)
    }

    pub fn exp_array<T: Real>(x: &[T], y: &mut [T]) {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") && std::arch::is_x86_feature_detected!("avx512dq") {
                return unsafe { avx512(x, y) };
            }
            if std::arch::is_x86_feature_detected!("avx2") {
                return unsafe { avx2(x, y) };
            }
        }
        body(x, y)
    }
}

/// The DRQN's recurrence at the paper's MPE size: 96 sequences (32 teams of 3), T = 26, H = 64.
fn bench_gru(c: &mut Criterion) {
    let mut g = c.benchmark_group("gru_f32_mpe");
    g.measurement_time(Duration::from_secs(3)).warm_up_time(Duration::from_millis(500)).sample_size(30);
    let d = GruDims::new(96, 26, 64).unwrap();
    let mut rng = Rng(11);
    let gi: Vec<f32> = rng.vec(96 * 26 * 192, 1.0, 0.0);
    let h0: Vec<f32> = rng.vec(96 * 64, 0.5, 0.0);
    let w: Vec<f32> = rng.vec(192 * 64, 0.1, 0.0);
    let b: Vec<f32> = rng.vec(192, 0.1, 0.0);
    let dout: Vec<f32> = rng.vec(96 * 26 * 64, 1.0, 0.0);
    let (mut out, mut saved) = (vec![0f32; 96 * 26 * 64], vec![0f32; 96 * 26 * 256]);
    gru_forward(&gi, &h0, &w, &b, d, &mut out, Some(&mut saved)).unwrap();
    let (mut dgi, mut dgh, mut dh0) = (vec![0f32; gi.len()], vec![0f32; gi.len()], vec![0f32; h0.len()]);
    for threads in pools() {
        g.bench_function(BenchmarkId::new("forward_saving", &threads.name), |bch| {
            bch.iter(|| threads.run(|| gru_forward(&gi, &h0, &w, &b, d, &mut out, Some(&mut saved)).unwrap()))
        });
        g.bench_function(BenchmarkId::new("forward", &threads.name), |bch| {
            bch.iter(|| threads.run(|| gru_forward(&gi, &h0, &w, &b, d, &mut out, None).unwrap()))
        });
        g.bench_function(BenchmarkId::new("backward", &threads.name), |bch| {
            bch.iter(|| threads.run(|| gru_backward(&dout, &h0, &h0, &out, &saved, &w, d, &mut dgi, &mut dgh, &mut dh0).unwrap()))
        });
    }
    g.finish();
}

/// One acting step of the DRQN for 8 paper predator-prey envs (24 agents: I = 24, H = 64, K = 5),
/// on the calling thread as the bindings run it.
fn bench_drqn(c: &mut Criterion) {
    let mut g = c.benchmark_group("drqn_step_f32_mpe");
    g.measurement_time(Duration::from_secs(2)).warm_up_time(Duration::from_millis(300)).sample_size(50);
    let (m, i, h, k) = (24, 24, 64, 5);
    let d = DrqnDims::new(m, i, h, k).unwrap();
    let mut rng = Rng(12);
    let w: Vec<Vec<f32>> = [h * i, h, 3 * h * h, 3 * h, 3 * h * h, 3 * h, k * h, k].iter().map(|&n| rng.vec(n, 0.2, 0.0)).collect();
    let p = DrqnParams::from_slices(std::array::from_fn(|j| w[j].as_slice()));
    let (x, h0): (Vec<f32>, Vec<f32>) = (rng.vec(m * i, 1.0, 0.0), rng.vec(m * h, 0.5, 0.0));
    let (mut q, mut h1) = (vec![0f32; m * k], vec![0f32; m * h]);
    g.bench_function("step_24_agents", |bch| bch.iter(|| on_calling_thread(|| drqn_step(&x, &h0, &p, d, &mut q, &mut h1)).unwrap()));
    g.finish();
}

/// The learner's DRQN passes at the paper's MPE size: 96 sequences (32 teams of 3), T = 26,
/// I = 24, H = 64, K = 5: forward with and without saving, and the backward.
fn bench_drqn_sequence(c: &mut Criterion) {
    let mut g = c.benchmark_group("drqn_sequence_f32_mpe");
    g.measurement_time(Duration::from_secs(3)).warm_up_time(Duration::from_millis(500)).sample_size(30);
    let (n, t, i, h, k) = (96, 26, 24, 64, 5);
    let d = DrqnSequenceDims::new(n, t, i, h, k).unwrap();
    let mut rng = Rng(13);
    let w: Vec<Vec<f32>> = d.param_sizes().iter().map(|&len| rng.vec(len, 0.2, 0.0)).collect();
    let p = DrqnParams::from_slices(std::array::from_fn(|j| w[j].as_slice()));
    let (x, h0, dq): (Vec<f32>, Vec<f32>, Vec<f32>) = (rng.vec(n * t * i, 1.0, 0.0), vec![0f32; n * h], rng.vec(n * t * k, 1.0, 0.0));
    let (mut q, mut out, mut act, mut gates) =
        (vec![0f32; n * t * k], vec![0f32; n * t * h], vec![0f32; n * t * h], vec![0f32; n * t * 4 * h]);
    drqn_sequence_forward(&x, &h0, &p, d, &mut q, &mut out, Some(DrqnSaved { activations: &mut act, gates: &mut gates })).unwrap();
    let (mut dh0, mut grads) = (vec![0f32; n * h], vec![0f32; d.param_sizes().iter().sum()]);
    for threads in pools() {
        g.bench_function(BenchmarkId::new("forward_saving", &threads.name), |bch| {
            bch.iter(|| {
                threads.run(|| {
                    let saved = DrqnSaved { activations: &mut act, gates: &mut gates };
                    drqn_sequence_forward(&x, &h0, &p, d, &mut q, &mut out, Some(saved)).unwrap()
                })
            })
        });
        g.bench_function(BenchmarkId::new("forward", &threads.name), |bch| {
            bch.iter(|| threads.run(|| drqn_sequence_forward(&x, &h0, &p, d, &mut q, &mut out, None).unwrap()))
        });
        g.bench_function(BenchmarkId::new("backward", &threads.name), |bch| {
            bch.iter(|| {
                threads.run(|| drqn_sequence_backward(&dq, &h0, &x, &h0, &p, &act, &out, &gates, d, None, &mut dh0, &mut grads).unwrap())
            })
        });
    }
    g.finish();
}

/// One physics step of N predator-prey worlds (4 agents, 6 entities, all colliding, K = 5),
/// positions in a 0.5 box so that some pairs touch; N = 8 (the lockstep runner) and 64.
fn bench_particle(c: &mut Criterion) {
    let mut g = c.benchmark_group("particle_step_predator_prey");
    g.measurement_time(Duration::from_secs(2)).warm_up_time(Duration::from_millis(300)).sample_size(50);
    let (na, ne, k) = (4, 6, 5);
    let dirs = [[0.0, 0.0], [1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]];
    let accel = [3.0, 3.0, 3.0, 4.0];
    let force: Vec<f64> = accel.iter().flat_map(|a| dirs.iter().flat_map(move |d| [a * a * d[0], a * a * d[1]])).collect();
    let size = [0.075, 0.075, 0.075, 0.05, 0.2, 0.2];
    let contact: Vec<f64> = (0..na).flat_map(|a| (0..ne).map(move |b| size[a] + size[b])).collect();
    let caps = [1.0, 1.0, 1.0, 1.3];
    let t = ParticleTables { force: &force, contact_dist: &contact, max_speed: &caps };
    let mut rng = Rng(14);
    for n in [8usize, 64] {
        let d = ParticleDims::new(n, na, ne, ne, k).unwrap();
        let (pos, vel) = (rng.vec(n * ne * 2, 0.5, 0.0), rng.vec(n * na * 2, 1.0, 0.0));
        let actions: Vec<i64> = (0..n * na).map(|i| (i % k) as i64).collect();
        let (mut p, mut v, mut r, mut s) =
            (vec![0.0; n * ne * 2], vec![0.0; n * na * 2], vec![0.0; n * na * ne * 2], vec![0.0; n * na * ne]);
        g.throughput(Throughput::Elements(n as u64));
        g.bench_function(BenchmarkId::new("worlds", n), |bch| {
            bch.iter(|| {
                let out = ParticleOut { pos: &mut p, vel: &mut v, rel: &mut r, dist: &mut s };
                particle_step(d, t, black_box(&actions), &pos, &vel, out).unwrap()
            })
        });
    }
    g.finish();
}

fn all(c: &mut Criterion) {
    bench_exp(c);
    bench_qmix::<f32>(c, "f32");
    bench_qmix::<f64>(c, "f64");
    bench_small_ops(c);
    bench_gru(c);
    bench_drqn(c);
    bench_drqn_sequence(c);
    bench_particle(c);
}

criterion_group!(benches, all);
criterion_main!(benches);
