//! Inputs the fuzz targets (`rust/kernels/fuzz`) found crashing a kernel, each reduced to the
//! call it made: every one must now be a clean error (or the right value), never a panic.
//!
//! Two kinds so far. Dimension structs have public fields, so a caller can build one without its
//! checked constructor: sizes of 0 or sizes whose products overflow reached the kernels, which
//! then overflowed a multiplication (a panic with overflow checks, a wrong but accepted length
//! without) or split a buffer into chunks of 0. And sizes passed as plain numbers (returns,
//! softmax, the mixing embedding E) were multiplied unchecked. A third kind gave a wrong value
//! without a word: finite particle positions at distance 0 turned into NaN (`particle_step`).
//! And one found a fuzz target's own claim too strong (`td_lambda_targets`): finite terminated
//! flags whose sum overflows give NaN, as PyMARL's formula does; that value is pinned here.

use crate::drqn::{drqn_step, DrqnDims, DrqnParams};
use crate::drqn_sequence::{drqn_sequence_backward, drqn_sequence_forward, DrqnSequenceDims};
use crate::error::KernelError;
use crate::gru::{gru_backward, gru_forward, GruDims};
use crate::particle::{particle_step, ParticleDims, ParticleOut, ParticleTables};
use crate::qmix::{full_space_target, qmix_subspace_target, QMixWeights};
use crate::returns::{discounted_returns, lambda_returns, td_lambda_targets};
use crate::softmax::softmax_value;
use crate::subspace::{greedy_actions, subspace_mask, subspace_utilities, Dims};
use crate::vdn::vdn_subspace_target;

const HUGE: usize = usize::MAX / 2 + 1;

fn refused<T: std::fmt::Debug>(result: crate::Result<T>) -> KernelError {
    result.expect_err("the kernel accepted an impossible shape")
}

#[test]
fn subspace_dims_built_without_new() {
    // fuzz: subspace_vdn, n·K overflowed in Dims::per_state (f32, empty buffers)
    let dims = Dims { states: 1, agents: HUGE, actions: 2 };
    let (mut out, mut g) = ([0f32; 1], [0i64; 1]);
    refused(vdn_subspace_target::<f32>(&[], &[], None, dims, 1.0, false, &mut out, &mut g));
    let mix = QMixWeights::<f32> { w1: &[], b1: &[], w2: &[], b2: &[0.0], embed: 1 };
    refused(qmix_subspace_target(&[], &[], mix, mix, None, dims, 1.0, false, &mut out, &mut g));
    refused(greedy_actions::<f32>(&[], None, dims, &mut g));
    refused(subspace_utilities::<f32>(&[], &[0], dims, &mut []));
    // no action: availability rows of 0 actions were split with chunks_exact(0)
    let dims = Dims { states: 1, agents: 1, actions: 0 };
    refused(vdn_subspace_target::<f64>(&[], &[], Some(&[]), dims, 1.0, false, &mut [0.0], &mut [0]));
    // (these two refused such dims before, through other checks; now through Dims::checked)
    refused(subspace_mask(&[0], Some(&[]), dims, false, &mut []));
    refused(full_space_target::<f64>(
        &[],
        &[],
        QMixWeights { w1: &[], b1: &[], w2: &[], b2: &[0.0], embed: 1 },
        QMixWeights { w1: &[], b1: &[], w2: &[], b2: &[0.0], embed: 1 },
        dims,
        1.0,
        16,
        &mut [0.0],
    ));
}

#[test]
fn mixing_embedding_whose_buffers_overflow() {
    // E is a plain number: S·n·E overflowed in QMixWeights::validate
    let dims = Dims::new(2, 2, 2).unwrap();
    let mix = QMixWeights::<f64> { w1: &[], b1: &[], w2: &[], b2: &[0.0; 2], embed: HUGE };
    let err = refused(qmix_subspace_target(&[0.0; 8], &[0.0; 8], mix, mix, None, dims, 1.0, false, &mut [0.0; 2], &mut [0; 4]));
    assert!(matches!(err, KernelError::Value(m) if m.contains("overflows")));
}

#[test]
fn gru_dims_built_without_new() {
    // fuzz: gru_backward, N·T·H overflowed in check_shape (f64, empty buffers)
    let d = GruDims { rows: HUGE, steps: 2, hidden: 1 };
    refused(gru_backward::<f64>(&[], &[], &[], &[], &[], &[0.0; 3], d, &mut [], &mut [], &mut []));
    refused(gru_forward::<f64>(&[], &[], &[0.0; 3], &[0.0; 3], d, &mut [], None));
    // H = 0: every buffer is empty, and the rows were split into chunks of 0 elements
    let d = GruDims { rows: 1, steps: 1, hidden: 0 };
    refused(gru_forward::<f32>(&[], &[], &[], &[], d, &mut [], None));
    refused(gru_backward::<f32>(&[], &[], &[], &[], &[], &[], d, &mut [], &mut [], &mut []));
}

/// The parameters of H = 0 hidden units and one action: all empty but fc2's bias.
fn params_without_hidden_units() -> DrqnParams<'static, f64> {
    DrqnParams::from_slices([&[], &[], &[], &[], &[], &[], &[], &[0.0]])
}

#[test]
fn drqn_dims_built_without_new() {
    // H = 0: all eight parameters empty; the rows of one step and of a sequence block were
    // split into chunks of 0 elements
    let d = DrqnDims { rows: 1, inputs: 1, hidden: 0, actions: 1 };
    refused(drqn_step(&[0.0], &[], &params_without_hidden_units(), d, &mut [0.0], &mut []));
    let d = DrqnSequenceDims { rows: 1, steps: 1, inputs: 1, hidden: 0, actions: 1 };
    refused(drqn_sequence_forward(&[0.0], &[], &params_without_hidden_units(), d, &mut [0.0], &mut [], None));
    // fuzz: drqn_sequence_backward, N·T·K overflowed in check_shape (f64)
    let d = DrqnSequenceDims { rows: HUGE, steps: 2, inputs: 1, hidden: 1, actions: 1 };
    let grads = &mut [0.0; 0];
    refused(drqn_sequence_backward(&[], &[], &[], &[], &params_without_hidden_units(), &[], &[], &[], d, None, &mut [], grads));
}

#[test]
fn particle_dims_built_without_new() {
    // fuzz: particle_step, Na·K·2 overflowed in ParticleTables::check
    let d = ParticleDims { envs: 1, agents: HUGE, entities: HUGE, colliders: 0, actions: 2 };
    let tables = ParticleTables { force: &[], contact_dist: &[], max_speed: &[] };
    let out = ParticleOut { pos: &mut [], vel: &mut [], rel: &mut [], dist: &mut [] };
    refused(particle_step(d, tables, &[], &[], &[], out));
    // fewer entities than agents, or colliders past the entities: out-of-range rows
    for d in [
        ParticleDims { envs: 1, agents: 2, entities: 1, colliders: 0, actions: 1 },
        ParticleDims { envs: 1, agents: 1, entities: 1, colliders: 2, actions: 1 },
    ] {
        let (na, ne, nc) = (d.agents, d.entities, d.colliders);
        let (force, contact, caps) = (vec![0.0; na * 2], vec![0.1; na * nc], vec![1.0; na]);
        let tables = ParticleTables { force: &force, contact_dist: &contact, max_speed: &caps };
        let (pos, vel) = (vec![0.0; ne * 2], vec![0.0; na * 2]);
        let (mut p, mut v, mut r, mut s) = (vec![0.0; ne * 2], vec![0.0; na * 2], vec![0.0; na * ne * 2], vec![0.0; na * ne]);
        let out = ParticleOut { pos: &mut p, vel: &mut v, rel: &mut r, dist: &mut s };
        refused(particle_step(d, tables, &vec![0; na], &pos, &vel, out));
    }
}

#[test]
fn sizes_passed_as_numbers_that_overflow() {
    // B·T, B·(T-1)·A and rows·width were multiplied unchecked
    refused(discounted_returns::<f64>(&[], &[], HUGE, 2, 0.9, &mut []));
    refused(lambda_returns::<f32>(&[], &[], &[], &[], 2, HUGE, 0.9, 0.5, &mut []));
    refused(td_lambda_targets::<f64>(&[], &[], &[], &[], HUGE, 3, 1, 0.9, 0.5, &mut []));
    refused(td_lambda_targets::<f64>(&[0.0; 2], &[0.0; 2], &[1.0; 2], &[], 1, 3, HUGE, 0.9, 0.5, &mut []));
    refused(softmax_value::<f32>(&[], &[], None, 2, HUGE, 1.0, &mut [0.0; 2]));
}

#[test]
fn no_batch_with_sizes_whose_products_overflow() {
    // fuzz: td_lambda_targets, B = 0 (every buffer empty) but T·A overflowed
    refused(td_lambda_targets::<f64>(&[], &[], &[], &[], 0, 1 << 33, 1 << 33, 0.9, 0.5, &mut []));
    // S = 0 (and N = 0) passed Dims::new (ParticleDims::new) whatever n·K (Na·nC) were
    assert!(Dims::new(0, HUGE, 2).is_err());
    let dims = Dims { states: 0, agents: HUGE, actions: 2 };
    refused(vdn_subspace_target::<f32>(&[], &[], None, dims, 1.0, false, &mut [], &mut []));
    assert!(ParticleDims::new(0, 1 << 31, 1 << 33, 1 << 33, 1).is_err());
}

#[test]
fn particle_step_colliders_at_the_same_position() {
    // fuzz: particle_step, an agent and a colliding landmark at exactly the same finite position:
    // the contact direction was 0/0 and the step returned NaN velocities and positions (Ok)
    let x = 48.1875;
    let d = ParticleDims::new(1, 1, 2, 2, 2).unwrap();
    let (force, contact_dist, max_speed) = ([x; 4], [x; 2], [x]);
    let tables = ParticleTables { force: &force, contact_dist: &contact_dist, max_speed: &max_speed };
    let (pos, vel) = ([x, x, x, x], [x, -144.578125]);
    let (mut p, mut v, mut rel, mut dist) = ([0.0; 4], [0.0; 2], [0.0; 4], [0.0; 2]);
    let out = ParticleOut { pos: &mut p, vel: &mut v, rel: &mut rel, dist: &mut dist };
    let err = particle_step(d, tables, &[0], &pos, &vel, out).expect_err("a 0/0 contact was accepted");
    assert!(err.to_string().contains("agent 0 and collider 1 of env 0 are at the same position"), "{err}");
    assert_eq!(p, [0.0; 4], "written before the check");
    // a landmark 1e-200 away: r = sqrt(dx^2) underflows to 0 too (dx/0 = inf, then inf/inf = NaN)
    let pos = [0.0, 0.0, 1e-200, 0.0];
    let out = ParticleOut { pos: &mut p, vel: &mut v, rel: &mut rel, dist: &mut dist };
    refused(particle_step(d, tables, &[0], &pos, &vel, out));
    // 1e-150 apart, r = 1e-150 > 0: a finite, very large push, accepted and capped
    let pos = [0.0, 0.0, 1e-150, 0.0];
    let out = ParticleOut { pos: &mut p, vel: &mut v, rel: &mut rel, dist: &mut dist };
    particle_step(d, tables, &[0], &pos, &vel, out).unwrap();
    assert!(v.iter().chain(&p).all(|e| e.is_finite()), "{v:?} {p:?}");
}

#[test]
fn td_lambda_targets_flags_whose_sum_overflows() {
    // fuzz: td_lambda_targets with zero rewards and target values and finite terminated flags
    // gave NaN, where the target claimed 0. PyMARL's build_td_lambda_targets starts from
    // target_qs_(T-1)·(1 - sum_t terminated_t): two flags of f32::MAX sum to inf and 0·(-inf) is
    // NaN, carried back through every step by lambda·gamma·ret_(t+1). The kernel computes that
    // formula (tests/test_returns.py checks it against the transcription of PyMARL's code); the
    // other episode, whose flags sum to 1, keeps its zeros.
    let (batch, time, width) = (2, 3, 2);
    let rewards = [0.0f32; 4];
    let terminated = [f32::MAX, f32::MAX, 0.0, 1.0]; // (B, T-1)
    let mask = [1.0f32; 4];
    let target_qs = [0.0f32; 12]; // (B, T, A)
    let mut out = [7.0f32; 8]; // (B, T-1, A)
    td_lambda_targets(&rewards, &terminated, &mask, &target_qs, batch, time, width, 0.99, 0.6, &mut out).unwrap();
    assert!(out[..4].iter().all(|x| x.is_nan()), "{out:?}");
    assert_eq!(out[4..], [0.0; 4]);
}
