//! One physics step of N particle worlds: the authors' fork of the multi-agent particle
//! environments (Pan et al. 2021, `ling-pan/RES`), spec `paper-particle-tasks.md` §1.
//!
//! ```text
//! F_a   = T[a, u_a]                                   action force (a table row, §1.3)
//! F_a  -= C·(p_b − p_a)/r_ab·pen_ab, b = 0..nC−1       soft contacts in partner order (§1.4)
//!         pen = k·logaddexp(0, −(r − r_min)/k), r_ab = |p_b − p_a| (r := 1 for b = a)
//! v_a   = 0.75·v_a + (F_a/m)·dt                        velocity first (§1.5)
//! v_a   = v_a/|v_a|·cap_a                 if |v_a| > cap_a
//! p_a  += v_a·dt
//! rel[a, j] = p_j − p_a, dist[a, j] = sqrt(Δx² + Δy²)  of the new positions (what agents see)
//! ```
//!
//! Every operation is float64 in the order of the numpy transcription
//! (`res_core.envs.paper.physics`), which itself follows the fork's `core.py`, so a step is
//! bit-identical to it (the Python tests compare them bit for bit). `exp` and `log1p` are the
//! C library's, as numpy's `logaddexp` calls them. Environments are independent; they run one
//! after the other on the calling thread (a step of one world is ~100 ns of work).
//!
//! Layout (row-major): `pos` (N, Ne, 2), entities 0..Na−1 are the agents; `vel` (N, Na, 2);
//! `actions` (N, Na); `force_table` (Na, K, 2); `contact_dist` (Na, nC) = s_a + s_b; `max_speed`
//! (Na,), +inf = no cap. The colliders are the entity prefix 0..nC−1 and include every agent (or
//! nC = 0: no contacts).

use crate::error::{check_len, KernelError, Result};

/// dt, s per step (§1.5).
pub const DT: f64 = 0.1;
/// 1 − damping: velocities keep this fraction each step (§1.5).
pub const VELOCITY_KEPT: f64 = 1.0 - 0.25;
/// C, the contact force per unit of penetration (§1.4).
pub const CONTACT_FORCE: f64 = 100.0;
/// k, the contact margin (§1.4).
pub const CONTACT_MARGIN: f64 = 0.001;
/// Every entity's mass (§1.1).
pub const MASS: f64 = 1.0;
/// logaddexp(0, x) is exactly +0 below this (exp underflows), so the penetration is only
/// evaluated above it, as in the numpy transcription.
pub const SOFTPLUS_ZERO_BELOW: f64 = -750.0;
/// ln 2, numpy's `NPY_LOGE2`.
const LN_2: f64 = std::f64::consts::LN_2;

/// Sizes of one step: N worlds, Na agents, Ne entities, nC colliders, K actions.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ParticleDims {
    pub envs: usize,
    pub agents: usize,
    pub entities: usize,
    pub colliders: usize,
    pub actions: usize,
}

impl ParticleDims {
    pub fn new(envs: usize, agents: usize, entities: usize, colliders: usize, actions: usize) -> Result<Self> {
        if agents == 0 || actions == 0 {
            return Err(KernelError::Shape(format!("particle_step: Na and K must be at least 1, got Na = {agents}, K = {actions}")));
        }
        if entities < agents {
            return Err(KernelError::Shape(format!("pos: {entities} entities cannot hold the {agents} agents of vel")));
        }
        if colliders != 0 && (colliders < agents || colliders > entities) {
            return Err(KernelError::Shape(format!(
                "contact_dist: the colliders must include every agent and be entities, got nC = {colliders} for Na = {agents}, Ne = {entities}"
            )));
        }
        // (N, Na, Ne, 2) is the largest buffer; (Na, K, 2) the table. Na·Ne·2 first: with N = 0
        // the buffers are empty, but the tables are not (contact_dist is Na·nC, nC <= Ne)
        let largest = agents.checked_mul(entities).and_then(|x| x.checked_mul(2)).and_then(|x| x.checked_mul(envs.max(1)));
        let table = agents.checked_mul(actions).and_then(|x| x.checked_mul(2));
        if largest.zip(table).is_none_or(|(a, b)| a.max(b) > isize::MAX as usize / 8) {
            return Err(KernelError::Value(format!(
                "N = {envs}, Na = {agents}, Ne = {entities}, K = {actions} overflow the address space"
            )));
        }
        Ok(Self { envs, agents, entities, colliders, actions })
    }

    /// These sizes through [`ParticleDims::new`]'s checks (the fields are public: a caller can
    /// skip them, and the step checks again before it indexes).
    pub fn checked(self) -> Result<Self> {
        Self::new(self.envs, self.agents, self.entities, self.colliders, self.actions)
    }
}

/// The static tables of one task.
#[derive(Clone, Copy, Debug)]
pub struct ParticleTables<'a> {
    /// (Na, K, 2) action force of every (agent, action).
    pub force: &'a [f64],
    /// (Na, nC) contact distance r_min = s_a + s_b.
    pub contact_dist: &'a [f64],
    /// (Na,) speed caps, +inf for none.
    pub max_speed: &'a [f64],
}

impl ParticleTables<'_> {
    fn check(&self, d: ParticleDims) -> Result<()> {
        check_len("force_table", self.force.len(), d.agents * d.actions * 2)?;
        check_len("contact_dist", self.contact_dist.len(), d.agents * d.colliders)?;
        check_len("max_speed", self.max_speed.len(), d.agents)?;
        if let Some(x) = self.force.iter().find(|x| !x.is_finite()) {
            return Err(KernelError::Value(format!("force_table: entries must be finite, got {x}")));
        }
        if let Some(x) = self.contact_dist.iter().find(|x| !(x.is_finite() && **x >= 0.0)) {
            return Err(KernelError::Value(format!("contact_dist: entries must be finite and >= 0, got {x}")));
        }
        if let Some(x) = self.max_speed.iter().find(|x| x.is_nan() || **x <= 0.0) {
            return Err(KernelError::Value(format!("max_speed: caps must be > 0 (+inf for none), got {x}")));
        }
        Ok(())
    }
}

/// The outputs of [`particle_step`].
pub struct ParticleOut<'a> {
    /// (N, Ne, 2) positions after the step (landmarks copied).
    pub pos: &'a mut [f64],
    /// (N, Na, 2) agent velocities after the step.
    pub vel: &'a mut [f64],
    /// (N, Na, Ne, 2) p_j − p_a of the new positions.
    pub rel: &'a mut [f64],
    /// (N, Na, Ne) |p_j − p_a| of the new positions.
    pub dist: &'a mut [f64],
}

/// numpy's `logaddexp(0, x)` (`npy_logaddexp`): `0 + log1p(exp(x))` for x < 0,
/// `x + log1p(exp(−x))` for x > 0, ln 2 at 0.
fn logaddexp_zero(x: f64) -> f64 {
    if x == 0.0 {
        return 0.0 + LN_2;
    }
    let tmp = 0.0 - x;
    if tmp > 0.0 {
        0.0 + (-tmp).exp().ln_1p()
    } else if tmp <= 0.0 {
        x + tmp.exp().ln_1p()
    } else {
        tmp // NaN
    }
}

/// `(rel, dist)` of one world's positions `pos` (Ne, 2) into `rel` (Na, Ne, 2), `dist` (Na, Ne).
fn geometry(pos: &[f64], agents: usize, rel: &mut [f64], dist: &mut [f64]) {
    let ne = pos.len() / 2;
    for a in 0..agents {
        let (ax, ay) = (pos[2 * a], pos[2 * a + 1]);
        for j in 0..ne {
            let (dx, dy) = (pos[2 * j] - ax, pos[2 * j + 1] - ay);
            rel[2 * (a * ne + j)] = dx;
            rel[2 * (a * ne + j) + 1] = dy;
            dist[a * ne + j] = (dx * dx + dy * dy).sqrt();
        }
    }
}

/// The first (env, agent, collider b != agent) whose distance r_ab = sqrt(dx² + dy²), computed from
/// the same differences as the contact loop, is 0: there the contact term (p_b − p_a)/r_ab·pen is
/// 0/0. (sqrt(x) is 0 exactly when x is, so the square is compared.)
fn coincident_contact(pos: &[f64], agents: usize, entities: usize, colliders: usize) -> Option<(usize, usize, usize)> {
    for (w, p) in pos.chunks_exact(entities * 2).enumerate() {
        for a in 0..agents {
            for b in (0..colliders).filter(|&b| b != a) {
                let (dx, dy) = (p[2 * b] - p[2 * a], p[2 * b + 1] - p[2 * a + 1]);
                if dx * dx + dy * dy == 0.0 {
                    return Some((w, a, b));
                }
            }
        }
    }
    None
}

/// One step of every world (the module's equations): reads `pos`, `vel` and the world-order
/// `actions`, writes `out`. Checked before anything is written: actions in [0, K), finite
/// positions and velocities, and no two colliders at distance 0 (their contact direction is
/// undefined; the authors' numpy gives NaN there, which would reach every observation).
pub fn particle_step(
    d: ParticleDims,
    t: ParticleTables<'_>,
    actions: &[i64],
    pos: &[f64],
    vel: &[f64],
    out: ParticleOut<'_>,
) -> Result<()> {
    let d = d.checked()?;
    let (n, na, ne, nc, k) = (d.envs, d.agents, d.entities, d.colliders, d.actions);
    t.check(d)?;
    check_len("actions", actions.len(), n * na)?;
    check_len("pos", pos.len(), n * ne * 2)?;
    check_len("vel", vel.len(), n * na * 2)?;
    check_len("pos (out)", out.pos.len(), n * ne * 2)?;
    check_len("vel (out)", out.vel.len(), n * na * 2)?;
    check_len("rel", out.rel.len(), n * na * ne * 2)?;
    check_len("dist", out.dist.len(), n * na * ne)?;
    if let Some(i) = actions.iter().position(|&u| u < 0 || u as u64 >= k as u64) {
        return Err(KernelError::Value(format!(
            "actions: action indices must be in [0, {k}), got {} (env {}, agent {})",
            actions[i],
            i / na,
            i % na
        )));
    }
    if let Some(x) = pos.iter().chain(vel).find(|x| !x.is_finite()) {
        return Err(KernelError::Value(format!("pos, vel: entries must be finite, got {x}")));
    }
    if n == 0 {
        return Ok(());
    }
    if let Some((w, a, b)) = coincident_contact(pos, na, ne, nc) {
        return Err(KernelError::Value(format!(
            "pos: agent {a} and collider {b} of env {w} are at the same position (|p_b - p_a| = 0): their contact \
             force's direction (p_b - p_a)/|p_b - p_a| is 0/0, which the authors' physics turns into NaN"
        )));
    }
    let mut force = vec![0.0f64; na * 2];
    let worlds = pos
        .chunks_exact(ne * 2)
        .zip(vel.chunks_exact(na * 2))
        .zip(actions.chunks_exact(na))
        .zip(out.pos.chunks_exact_mut(ne * 2))
        .zip(out.vel.chunks_exact_mut(na * 2))
        .zip(out.rel.chunks_exact_mut(na * ne * 2))
        .zip(out.dist.chunks_exact_mut(na * ne));
    for ((((((p, v), u), p_new), v_new), rel), dist) in worlds {
        for a in 0..na {
            let row = (a * k + u[a] as usize) * 2;
            force[2 * a] = t.force[row];
            force[2 * a + 1] = t.force[row + 1];
            let (ax, ay) = (p[2 * a], p[2 * a + 1]);
            for b in 0..nc {
                // the numpy transcription's g = C·d/(r + [b == a])·pen, subtracted partner by partner
                let (dx, dy) = (p[2 * b] - ax, p[2 * b + 1] - ay);
                let r = (dx * dx + dy * dy).sqrt();
                let x = -(r - t.contact_dist[a * nc + b]) / CONTACT_MARGIN;
                let pen = if x > SOFTPLUS_ZERO_BELOW { logaddexp_zero(x) * CONTACT_MARGIN } else { 0.0 };
                let denom = r + if b == a { 1.0 } else { 0.0 };
                force[2 * a] -= CONTACT_FORCE * dx / denom * pen;
                force[2 * a + 1] -= CONTACT_FORCE * dy / denom * pen;
            }
        }
        for a in 0..na {
            let mut vx = v[2 * a] * VELOCITY_KEPT + (force[2 * a] / MASS) * DT;
            let mut vy = v[2 * a + 1] * VELOCITY_KEPT + (force[2 * a + 1] / MASS) * DT;
            let speed = (vx * vx + vy * vy).sqrt();
            let cap = t.max_speed[a];
            if speed > cap {
                vx = vx / speed * cap;
                vy = vy / speed * cap;
            }
            v_new[2 * a] = vx;
            v_new[2 * a + 1] = vy;
            p_new[2 * a] = p[2 * a] + vx * DT;
            p_new[2 * a + 1] = p[2 * a + 1] + vy * DT;
        }
        p_new[na * 2..].copy_from_slice(&p[na * 2..]);
        geometry(p_new, na, rel, dist);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two agents (accel 3, cap 1) and one landmark, all colliding, sizes 0.1, 0.1, 0.2.
    fn tables() -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let dirs = [[0.0, 0.0], [1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]];
        let force: Vec<f64> =
            (0..2).flat_map(|_| dirs.iter().flat_map(|d| [(1.0 * 3.0) * (3.0 * d[0]), (1.0 * 3.0) * (3.0 * d[1])])).collect();
        let contact = vec![0.2, 0.2, 0.3, 0.2, 0.2, 0.3];
        (force, contact, vec![1.0, 1.0])
    }

    /// (pos, vel, rel, dist) after the step.
    type Step = (Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>);

    fn run(pos: &[f64], vel: &[f64], actions: &[i64]) -> Result<Step> {
        let (force, contact, cap) = tables();
        let n = actions.len() / 2;
        let d = ParticleDims::new(n, 2, 3, 3, 5)?;
        let t = ParticleTables { force: &force, contact_dist: &contact, max_speed: &cap };
        let (mut p, mut v, mut r, mut s) = (vec![0.0; n * 6], vec![0.0; n * 4], vec![0.0; n * 12], vec![0.0; n * 6]);
        particle_step(d, t, actions, pos, vel, ParticleOut { pos: &mut p, vel: &mut v, rel: &mut r, dist: &mut s })?;
        Ok((p, v, r, s))
    }

    #[test]
    fn free_agents_follow_the_fork_update() {
        // far apart: no contact force. Agent 0 pushes +x from rest: v = 9·0.1 = 0.9, p += 0.09.
        // Agent 1 moves at 2 along y with no-op: 0.75·2 = 1.5 > cap 1 -> (0, 1), p += 0.1.
        let pos = [-0.5, 0.0, 0.5, 0.0, 0.0, 5.0];
        let vel = [0.0, 0.0, 0.0, 2.0];
        let (p, v, rel, dist) = run(&pos, &vel, &[1, 0]).unwrap();
        assert_eq!(v, vec![0.9, 0.0, 0.0, 1.0]);
        assert_eq!(p[..4], [-0.5 + 0.9 * DT, 0.0, 0.5, 0.0 + 1.0 * DT]);
        assert_eq!(p[4..], [0.0, 5.0]);
        // rel[0, 1] = p_1 − p_0, dist[0, 2] = |L − p_0|
        assert_eq!(rel[2], p[2] - p[0]);
        assert_eq!(rel[3], p[3] - p[1]);
        assert_eq!(dist[2], ((p[4] - p[0]).powi(2) + (p[5] - p[1]).powi(2)).sqrt());
        assert_eq!(dist[0], 0.0);
    }

    #[test]
    fn overlapping_agents_push_apart_by_the_soft_contact() {
        // 0.1 apart on x, r_min 0.2: pen = k·logaddexp(0, 100) = 0.1 + k·log1p(e^-100) ~ 0.1,
        // so each gets C·pen = 10 away from the other: v = 10·dt = 1.0 (at the cap, not over).
        let pos = [0.0, 0.0, 0.1, 0.0, 0.0, 9.0];
        let (_, v, _, _) = run(&pos, &[0.0; 4], &[0, 0]).unwrap();
        let pen = (100.0f64 + (-100.0f64).exp().ln_1p()) * CONTACT_MARGIN;
        let push = CONTACT_FORCE * 0.1 / 0.1 * pen * DT;
        assert!((v[0] + push).abs() < 1e-12 && (v[2] - push).abs() < 1e-12, "{v:?} vs ±{push}");
        assert!((push - 1.0).abs() < 1e-12);
        assert_eq!((v[1], v[3]), (0.0, 0.0));
    }

    #[test]
    fn logaddexp_matches_its_definition() {
        for x in [-700.0f64, -30.0, -1.5, -1e-9, 0.0, 1e-9, 0.7, 30.0, 700.0] {
            let exact: f64 = if x < 0.0 { f64::exp(x).ln_1p() } else { x + f64::exp(-x).ln_1p() };
            assert_eq!(logaddexp_zero(x), exact);
        }
        assert_eq!(logaddexp_zero(0.0), LN_2);
        assert!(logaddexp_zero(f64::NAN).is_nan());
    }

    #[test]
    fn worlds_are_independent() {
        let a = [-0.5, 0.0, 0.5, 0.0, 0.0, 5.0];
        let b = [0.0, 0.0, 0.1, 0.0, 0.0, 9.0];
        let both: Vec<f64> = a.iter().chain(&b).copied().collect();
        let (p1, v1, r1, s1) = run(&a, &[0.0; 4], &[1, 3]).unwrap();
        let (p2, v2, r2, s2) = run(&b, &[0.0; 4], &[2, 4]).unwrap();
        let (p, v, r, s) = run(&both, &[0.0; 8], &[1, 3, 2, 4]).unwrap();
        assert_eq!(p, [p1, p2].concat());
        assert_eq!(v, [v1, v2].concat());
        assert_eq!(r, [r1, r2].concat());
        assert_eq!(s, [s1, s2].concat());
    }

    #[test]
    fn bad_input_is_an_error_before_any_write() {
        let pos = [0.0; 6];
        let err = run(&pos, &[0.0; 4], &[0, 5]).unwrap_err();
        assert!(err.to_string().contains("actions: action indices must be in [0, 5), got 5 (env 0, agent 1)"), "{err}");
        assert!(run(&pos, &[0.0; 4], &[-1, 0]).is_err());
        assert!(run(&[0.0, f64::NAN, 0.0, 0.0, 0.0, 0.0], &[0.0; 4], &[0, 0]).is_err());
        assert!(ParticleDims::new(1, 3, 2, 0, 5).is_err());
        assert!(ParticleDims::new(1, 2, 3, 1, 5).is_err());
        assert!(ParticleDims::new(usize::MAX, 2, 3, 3, 5).is_err());
        let (force, contact, _) = tables();
        let d = ParticleDims::new(1, 2, 3, 3, 5).unwrap();
        let bad_cap = [1.0, f64::NAN];
        let t = ParticleTables { force: &force, contact_dist: &contact, max_speed: &bad_cap };
        let (mut p, mut v, mut r, mut s) = (vec![7.0; 6], vec![7.0; 4], vec![7.0; 12], vec![7.0; 6]);
        let out = ParticleOut { pos: &mut p, vel: &mut v, rel: &mut r, dist: &mut s };
        assert!(particle_step(d, t, &[0, 0], &pos, &[0.0; 4], out).is_err());
        assert_eq!(p, vec![7.0; 6]);
    }
}
