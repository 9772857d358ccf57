//! `SmaxBatch`: reset and up to 40 env steps of N SMAX battles, with actions that are usually
//! in [0, K) (available or not) and now and then outside, seeds now and then out of range, and
//! now and then a masked reset of some envs between steps.
//!
//! N is at most [`MAX_FUZZ_ENVS`]: `SmaxBatch` takes up to `MAX_ENVS` = 2^20 battles, some 2 GB
//! on the largest maps, which an input would get now and then (a raw `dim`), and then every
//! step would take seconds. A size in (64, MAX_ENVS] becomes 64; one past MAX_ENVS (or 0) still
//! reaches `SmaxBatch::new`, which must refuse it.
#![no_main]

use libfuzzer_sys::fuzz_target;
use res_core_kernels::smax::{map_names, ObserveOut, SmaxBatch, StepOut, MAP_SIZE, MAX_ENVS};
use res_core_kernels_fuzz::{check_error, Input};

/// The most battles one input steps (memory stays at a few MiB).
const MAX_FUZZ_ENVS: usize = 64;

fuzz_target!(|data: &[u8]| run(&mut Input::new(data)));

fn run(input: &mut Input) {
    let maps: Vec<&str> = map_names().collect();
    let pick = input.size(maps.len());
    let name = if pick == maps.len() { "MMM2" } else { maps[pick] };
    let n = match input.dim(5) {
        n if n > MAX_FUZZ_ENVS && n <= MAX_ENVS => MAX_FUZZ_ENVS,
        n => n,
    };
    let mut batch = match SmaxBatch::new(name, n) {
        Ok(b) => b,
        Err(e) => return check_error(&e),
    };
    let seeds: Vec<i64> = (0..input.len_for(Some(n)))
        .map(|_| if input.rarely(16) { -1 } else { i64::from(u32::from_le_bytes([input.byte(), input.byte(), input.byte(), input.byte()])) })
        .collect();
    if let Err(e) = batch.reset(&seeds) {
        return check_error(&e);
    }
    let sc = batch.scenario.clone();
    let (na, k, u) = (sc.allies, sc.ally_actions(), sc.units());
    let (mut reward, mut done, mut over, mut won) = (vec![0.0f32; n], vec![false; n], vec![false; n], vec![false; n]);
    let (mut obs, mut state, mut avail) = (vec![0.0f32; n * na * sc.obs_dim()], vec![0.0f32; n * sc.state_dim()], vec![false; n * na * k]);
    for _ in 0..input.size(40) {
        if input.rarely(8) {
            let mask: Vec<bool> = (0..input.len_for(Some(n))).map(|_| input.flag()).collect();
            if let Err(e) = batch.reset_where(&seeds, Some(&mask)) {
                check_error(&e);
            }
        }
        let check_avail = input.flag();
        let actions: Vec<i64> = (0..input.len_for(Some(n * na)))
            .map(|_| if input.rarely(32) { k as i64 } else { input.size(k - 1) as i64 })
            .collect();
        let out = StepOut { reward: &mut reward, done: &mut done, battle_over: &mut over, won: &mut won };
        if let Err(e) = batch.step(&actions, check_avail, out) {
            check_error(&e);
            continue;
        }
        batch.observe(ObserveOut { obs: &mut obs, world_state: &mut state, avail: &mut avail }).expect("sized by the scenario");
        assert!(reward.iter().all(|r| r.is_finite() && *r >= 0.0), "{reward:?}");
        assert!(obs.iter().chain(&state).all(|x| x.is_finite()));
        // stop is always available
        assert!(avail.chunks_exact(k).all(|a| a[4]));
        for (e, w) in batch.worlds().iter().enumerate() {
            assert!(!won[e] || over[e]);
            for i in 0..u {
                assert!(w.health[i] >= 0.0 && (w.health[i] > 0.0) == w.alive[i], "env {e} unit {i}");
                assert!(w.pos[i].iter().all(|&c| (-1.0..=MAP_SIZE + 1.0).contains(&c) || !w.alive[i]), "{:?}", w.pos[i]);
            }
        }
        if done.iter().all(|&d| d) {
            break;
        }
    }
}
