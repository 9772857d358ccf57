//! `particle_step`: one physics step of N particle worlds.
#![no_main]

use libfuzzer_sys::fuzz_target;
use res_core_kernels::{particle_step, ParticleDims, ParticleOut, ParticleTables};
use res_core_kernels_fuzz::{all_finite, check_error, dims_of, elements, Input};

fuzz_target!(|data: &[u8]| run(&mut Input::new(data)));

/// Action indices: usually in [0, K), now and then outside (-1, K, anything).
fn actions(input: &mut Input, len: Option<usize>, k: usize) -> Vec<i64> {
    let len = input.len_for(len);
    (0..len)
        .map(|_| match input.byte() {
            0..=3 => -1,
            4..=7 => k as i64,
            8 => i64::from_le_bytes([input.byte(), input.byte(), input.byte(), input.byte(), 0, 0, 0, input.byte()]),
            _ => input.size(k.max(1) - 1) as i64,
        })
        .collect()
}

fn run(input: &mut Input) {
    let (envs, agents) = (input.dim(6), input.dim(6));
    let entities = agents.saturating_add(input.dim(4));
    let colliders = if input.flag() { 0 } else { agents.saturating_add(input.size(entities.saturating_sub(agents))) };
    let k = input.dim(6);
    let literal = ParticleDims { envs, agents, entities, colliders, actions: k };
    let Some(d) = dims_of(input, literal, || ParticleDims::new(envs, agents, entities, colliders, k)) else { return };
    let force = input.buf::<f64>(elements(&[agents, k, 2]));
    // distances and caps are >= 0 when tame (their sign is what the table check refuses)
    let mut contact_dist = input.buf::<f64>(elements(&[agents, colliders]));
    let mut max_speed = input.buf::<f64>(Some(agents));
    if input.tame {
        contact_dist.iter_mut().for_each(|x| *x = x.abs());
        max_speed.iter_mut().for_each(|x| *x = if *x == 0.0 { f64::INFINITY } else { x.abs() });
    }
    let u = actions(input, elements(&[envs, agents]), k);
    let (pos, vel) = (input.buf::<f64>(elements(&[envs, entities, 2])), input.buf::<f64>(elements(&[envs, agents, 2])));
    let mut new_pos = vec![f64::NAN; input.len_for(elements(&[envs, entities, 2]))];
    let mut new_vel = vec![f64::NAN; input.len_for(elements(&[envs, agents, 2]))];
    let mut rel = vec![f64::NAN; input.len_for(elements(&[envs, agents, entities, 2]))];
    let mut dist = vec![f64::NAN; input.len_for(elements(&[envs, agents, entities]))];
    let tables = ParticleTables { force: &force, contact_dist: &contact_dist, max_speed: &max_speed };
    let out = ParticleOut { pos: &mut new_pos, vel: &mut new_vel, rel: &mut rel, dist: &mut dist };
    if let Err(err) = particle_step(d, tables, &u, &pos, &vel, out) {
        return check_error(&err);
    }
    let (na, ne) = (d.agents, d.entities);
    for w in 0..d.envs {
        // landmarks do not move; speeds respect the caps (up to rounding of v/|v|·cap)
        assert_eq!(new_pos[(w * ne + na) * 2..(w + 1) * ne * 2], pos[(w * ne + na) * 2..(w + 1) * ne * 2], "world {w}: a landmark moved");
        for a in 0..na {
            let (vx, vy) = (new_vel[(w * na + a) * 2], new_vel[(w * na + a) * 2 + 1]);
            let speed = (vx * vx + vy * vy).sqrt();
            assert!(!(speed > max_speed[a] * (1.0 + 1e-12)), "world {w} agent {a}: speed {speed} above its cap {}", max_speed[a]);
            assert_eq!(dist[(w * na + a) * ne + a], 0.0, "world {w} agent {a}: non-zero distance to itself");
        }
    }
    if input.tame {
        assert!(all_finite(&[&new_pos, &new_vel, &rel, &dist]), "finite inputs gave non-finite outputs");
    }
}
