//! SMAX (JaxMARL 0.2.0's `HeuristicEnemySMAX` with its defaults) natively: N battles in lockstep,
//! each the same episode as jaxmarl's for the same seed and ally actions.
//!
//! Defaults: 32 × 32 map, 8 world steps of 1/16 s per env step, unit_list observations,
//! discrete actions (0–3 move north/east/south/west, 4 stop, 5 + k attack enemy k), walls kill,
//! the enemy is jaxmarl's heuristic (attack_mode "closest", it shoots), won-battle bonus 1,
//! max_steps 100. Per env step (jaxmarl's `EnemySMAX.step_env` and `SMAX.step_env_no_decode`):
//!
//! ```text
//! key, k = split(key)                       the episode's stream (replay's loop)
//! k, enemy_key = split(k); enemy e acts on split(enemy_key, n_enemies)[e]     (heuristic_enemy.py)
//! 8 times: k, w = split(k); unit u draws its cooldown jitter from split(w, U)[u]
//!   move: p += v·speed·dt, clamped to the map;  attack: in range, both alive, cooldown <= 0:
//!   health −= damage, cooldown := weapon_cooldown + U(−dt, 2dt), else cooldown −= dt
//!   walls: p <= 0 or p >= 32 -> health 0;  alive = health > 0;  overlapping alive units pushed
//!   apart by (r_i + r_j)/d_ij − 1 of their offset, halved
//! done = no ally alive | no enemy alive | step >= 100 (the step count before this step: jaxmarl's
//!        episodes run to step 101 on a time limit); step += 1
//! reward = |Σ_enemies Δhealth / max_health| / n_enemies + [all enemies dead and an ally alive]
//! ```
//!
//! Every float is float32 in jaxmarl's order of operations, with a fused multiply-add wherever
//! XLA's CPU compiler (jax 0.10.2) contracts one, as read from the machine code it emits for
//! SMAX's step on each map: the norms (x² fused onto the rounded y², see [`norm`]), the uniform
//! draws, the collision sum, and the 2 × 2 rotation of the move vectors of a team of fewer than
//! 8. XLA leaves two kinds of array to the YNNPACK library, which does not fuse: the rotation of
//! a team of 8 or more, and the collision step's squared distances on the maps of 50 units or
//! more. The recorded episodes (tests/test_smax_replay.py) are then jaxmarl's bit for bit on
//! every map. The random streams are [`crate::jax_random`]'s.
//!
//! Layout: unit u < n_allies is ally u, then enemy u − n_allies (jaxmarl's agent order). Outputs
//! are row-major: obs (N, n_allies, obs_dim), world_state (N, 12·U), avail (N, n_allies, K).

use crate::error::{check_len, KernelError, Result};
use crate::jax_random::{self, Key};
use crate::real::fma_dispatch;
use crate::tasks::for_each_item_set;

/// Unit types: marine, marauder, stalker, zealot, zergling, hydralisk (jaxmarl's order).
pub const UNIT_TYPE_NAMES: [&str; 6] = ["marine", "marauder", "stalker", "zealot", "zergling", "hydralisk"];
pub const UNIT_TYPES: usize = 6;
const VELOCITY: [f32; UNIT_TYPES] = [3.15, 2.25, 4.13, 3.15, 4.13, 3.15];
const DAMAGE: [f32; UNIT_TYPES] = [9.0, 10.0, 13.0, 8.0, 5.0, 12.0];
const ATTACK_RANGE: [f32; UNIT_TYPES] = [5.0, 6.0, 6.0, 2.0, 2.0, 5.0];
const SIGHT_RANGE: [f32; UNIT_TYPES] = [9.0, 10.0, 10.0, 9.0, 8.0, 9.0];
const RADIUS: [f32; UNIT_TYPES] = [0.375, 0.5625, 0.625, 0.5, 0.375, 0.625];
const HEALTH: [f32; UNIT_TYPES] = [45.0, 125.0, 160.0, 150.0, 35.0, 80.0];
const WEAPON_COOLDOWN: [f32; UNIT_TYPES] = [0.61, 1.07, 1.87, 0.86, 0.5, 0.59];

/// A unit type's weapon cooldown in seconds (the scale of the observations' cooldown feature).
/// Panics on a type >= UNIT_TYPES (a Scenario's types are all below it).
pub fn weapon_cooldown(unit_type: usize) -> f32 {
    WEAPON_COOLDOWN[unit_type]
}

/// XLA's CPU compiler (jax 0.10.2) hands a dot of at least this many rows to YNNPACK, whose
/// kernel does not fuse multiply-adds; a smaller one it compiles itself, fused (the move
/// decoding of a team of fewer than 8 units).
const YNN_DOT_ROWS: usize = 8;
/// From this many units on (25m and 27m_vs_30m, the two largest maps of the table; the next is
/// 21) XLA hands the collision step's U × U squared distances and their sum to YNNPACK too. Its
/// library code is not in the compiled executable, so this one is inferred from the replays: the
/// two squares added without fusing, the sum over j fused in j order (every recorded 25m and
/// 27m_vs_30m episode is then bit for bit; with the squares fused, 25m seed 0 leaves jaxmarl's
/// battle).
const YNN_UNITS: usize = 50;
/// The square map's side (map_width = map_height = 32).
pub const MAP_SIZE: f32 = 32.0;
/// World steps per env step.
pub const WORLD_STEPS: usize = 8;
/// Seconds per world step.
pub const TIME_PER_STEP: f32 = 1.0 / 16.0;
/// jaxmarl's max_steps: done once an env step starts at this step count.
pub const MAX_STEPS: i32 = 100;
/// The most env steps an episode takes (the time limit ends it on step MAX_STEPS + 1).
pub const EPISODE_LIMIT: usize = MAX_STEPS as usize + 1;
/// Reward for winning: every enemy dead and an ally alive.
pub const WON_BATTLE_BONUS: f32 = 1.0;
/// Move north, east, south, west, and stop; attacks follow.
pub const MOVE_ACTIONS: usize = 5;
/// Features of another unit in an observation: health, Δx, Δy, last move (2), last target,
/// cooldown, unit type (6).
pub const UNIT_FEATURES: usize = 7 + UNIT_TYPES;
/// Own features: health, x, y, cooldown, unit type (6).
pub const OWN_FEATURES: usize = 4 + UNIT_TYPES;
/// World-state features per unit: the own features (position unscaled, cooldown unclipped),
/// then the team and type of every unit.
pub const STATE_FEATURES: usize = OWN_FEATURES + 2;

/// jaxmarl's map table without SMACv2: (name, allies, enemies, unit types of allies then enemies).
const MAPS: [(&str, usize, usize, &[u8]); 11] = [
    ("3m", 3, 3, &[0; 6]),
    ("2s3z", 5, 5, &[2, 2, 3, 3, 3, 2, 2, 3, 3, 3]),
    ("25m", 25, 25, &[0; 50]),
    ("3s5z", 8, 8, &[2, 2, 2, 3, 3, 3, 3, 3, 2, 2, 2, 3, 3, 3, 3, 3]),
    ("8m", 8, 8, &[0; 16]),
    ("5m_vs_6m", 5, 6, &[0; 11]),
    ("10m_vs_11m", 10, 11, &[0; 21]),
    ("27m_vs_30m", 27, 30, &[0; 57]),
    ("3s5z_vs_3s6z", 8, 9, &[2, 2, 2, 3, 3, 3, 3, 3, 2, 2, 2, 3, 3, 3, 3, 3, 3]),
    ("3s_vs_5z", 3, 5, &[2, 2, 2, 3, 3, 3, 3, 3]),
    ("6h_vs_8z", 6, 8, &[5, 5, 5, 5, 5, 5, 3, 3, 3, 3, 3, 3, 3, 3]),
];

/// The names of the maps [`Scenario::new`] knows, in jaxmarl's table order.
pub fn map_names() -> impl Iterator<Item = &'static str> {
    MAPS.iter().map(|m| m.0)
}

/// One map: its teams and unit types.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Scenario {
    pub name: &'static str,
    pub allies: usize,
    pub enemies: usize,
    /// (U,) type of every unit, allies first.
    pub unit_types: Vec<u8>,
}

impl Scenario {
    /// The map `name` of jaxmarl's table, or an error listing the valid names.
    pub fn new(name: &str) -> Result<Self> {
        let (name, allies, enemies, types) = *MAPS.iter().find(|m| m.0 == name).ok_or_else(|| {
            KernelError::Value(format!("unknown SMAX map {name:?}; valid maps: {}", map_names().collect::<Vec<_>>().join(", ")))
        })?;
        Ok(Self { name, allies, enemies, unit_types: types[..allies + enemies].to_vec() })
    }
    pub fn units(&self) -> usize {
        self.allies + self.enemies
    }
    /// K, an ally's actions: the moves, then one attack per enemy.
    pub fn ally_actions(&self) -> usize {
        MOVE_ACTIONS + self.enemies
    }
    /// An enemy's actions: the moves, then one attack per ally.
    pub fn enemy_actions(&self) -> usize {
        MOVE_ACTIONS + self.allies
    }
    /// An ally's observation length: every other unit's features, then its own.
    pub fn obs_dim(&self) -> usize {
        UNIT_FEATURES * (self.units() - 1) + OWN_FEATURES
    }
    /// The world state's length, 12·U.
    pub fn state_dim(&self) -> usize {
        STATE_FEATURES * self.units()
    }
    fn unit_type(&self, u: usize) -> usize {
        self.unit_types[u] as usize
    }
}

/// The heuristic enemy's memory (jaxmarl's `HeuristicPolicyState`), one per enemy.
#[derive(Clone, Debug, PartialEq)]
struct EnemyMemory {
    default_target: [f32; 2],
    last_attacked: i32,
}

const FRESH_MEMORY: EnemyMemory = EnemyMemory { default_target: [0.0, 0.0], last_attacked: -1 };

/// One battle: jaxmarl's `State` and the enemies' memories, plus the episode's key.
#[derive(Clone, Debug, PartialEq)]
pub struct World {
    pub pos: Vec<[f32; 2]>,
    pub health: Vec<f32>,
    pub alive: Vec<bool>,
    pub cooldown: Vec<f32>,
    pub prev_move: Vec<[f32; 2]>,
    pub prev_attack: Vec<i32>,
    /// env steps taken
    pub step: i32,
    /// the episode has ended (jaxmarl's state.done)
    pub done: bool,
    key: Key,
    memory: Vec<EnemyMemory>,
}

/// sqrt(x² + y²) as XLA's own CPU code computes jnp.linalg.norm of a 2-vector (jax 0.10.2, read
/// from the machine code of every norm in SMAX's step, reset and avail, scalar or vector): x²
/// fused onto the rounded y².
#[inline(always)]
fn norm(x: f32, y: f32) -> f32 {
    x.mul_add(x, y * y).sqrt()
}

#[inline(always)]
fn distance(a: [f32; 2], b: [f32; 2]) -> f32 {
    norm(a[0] - b[0], a[1] - b[1])
}

/// jaxmarl's `_decode_discrete_actions` of one action of a team of `team` units: move a < 4 is
/// R·((−1)^(a/2)·s, (−1)^(a/2 + a%2)·s), s = 1/√2, R the 45° rotation; stop and attacks do not
/// move. Attack actions are kept, moves become attack 0. XLA's CPU code fuses the dot's second
/// product onto the first for a team of fewer than 8 (north is (−1.27e−8, 0.99999994), not
/// (0, 1)); the YNNPACK kernel it calls for larger teams does not (jax 0.10.2).
#[inline(always)]
fn decode(action: i32, team: usize) -> ([f32; 2], i32) {
    if action >= MOVE_ACTIONS as i32 - 1 {
        let attack = if action > MOVE_ACTIONS as i32 - 1 { action } else { 0 };
        return ([0.0, 0.0], attack);
    }
    let s = 1.0f32 / 2.0f32.sqrt();
    let sign = |p: i32| if p % 2 == 0 { 1.0f32 } else { -1.0 };
    let v = [sign(action / 2) * s, sign(action / 2 + action % 2) * s];
    let r = [[s, -s], [s, s]];
    if team < YNN_DOT_ROWS {
        ([r[0][1].mul_add(v[1], r[0][0] * v[0]), r[1][1].mul_add(v[1], r[1][0] * v[0])], 0)
    } else {
        ([r[0][0] * v[0] + r[0][1] * v[1], r[1][0] * v[0] + r[1][1] * v[1]], 0)
    }
}

impl World {
    /// jaxmarl's reset of `HeuristicEnemySMAX` from the episode seed: key = PRNGKey(seed),
    /// (key, k) = split(key), reset(k): allies at (8, 16) and enemies at (24, 16), each plus
    /// U(−2, 2)², then pushed apart.
    pub fn reset(sc: &Scenario, seed: u32) -> Self {
        reset_world(sc, seed)
    }

    /// [`World::reset`]'s body, built twice by `reset_world` (with and without FMA).
    #[inline(always)]
    fn reset_body(sc: &Scenario, seed: u32) -> Self {
        let [key, k] = jax_random::split::<2>(jax_random::prng_key(seed));
        let reset_key = jax_random::split_nth(k, 1);
        let [_, ally_key, enemy_key] = jax_random::split::<3>(reset_key);
        let u = sc.units();
        let pos = (0..u)
            .map(|i| {
                let (noise_key, row, x0) =
                    if i < sc.allies { (ally_key, i, MAP_SIZE / 4.0) } else { (enemy_key, i - sc.allies, MAP_SIZE / 4.0 * 3.0) };
                let noise = |c: usize| jax_random::uniform(noise_key, (2 * row + c) as u64, -2.0, 2.0);
                [x0 + noise(0), MAP_SIZE / 2.0 + noise(1)]
            })
            .collect();
        let mut world = Self {
            pos,
            health: (0..u).map(|i| HEALTH[sc.unit_type(i)]).collect(),
            alive: vec![true; u],
            cooldown: vec![0.0; u],
            prev_move: vec![[0.0; 2]; u],
            prev_attack: vec![0; u],
            step: 0,
            done: false,
            key,
            memory: vec![FRESH_MEMORY; sc.enemies],
        };
        world.push_units_away(sc);
        world
    }

    /// Ally i's available actions into `avail` (K,): the moves if alive, stop always, attack k
    /// if alive and enemy k is alive and within the attack range.
    #[inline(always)]
    pub fn avail(&self, sc: &Scenario, i: usize, avail: &mut [bool]) {
        let alive = self.alive[i];
        avail[..MOVE_ACTIONS - 1].fill(alive);
        avail[MOVE_ACTIONS - 1] = true;
        let range = ATTACK_RANGE[sc.unit_type(i)];
        for k in 0..sc.enemies {
            let e = sc.allies + k;
            avail[MOVE_ACTIONS + k] = alive && self.alive[e] && distance(self.pos[e], self.pos[i]) < range;
        }
    }

    /// jaxmarl's `_observe_features(i, j)` into `f` (UNIT_FEATURES,), or zeros unless j is
    /// visible (closer than i's sight range) and both are alive.
    #[inline(always)]
    fn observe_unit(&self, sc: &Scenario, i: usize, j: usize, f: &mut [f32]) {
        f.fill(0.0);
        let sight = SIGHT_RANGE[sc.unit_type(i)];
        if !(self.alive[i] && self.alive[j] && distance(self.pos[j], self.pos[i]) < sight) {
            return;
        }
        let tj = sc.unit_type(j);
        let max_action = if j < sc.allies { sc.ally_actions() - 1 } else { sc.enemy_actions() - 1 } as f32;
        // with equal teams both branches are one constant, whose division XLA turns into a
        // product with its inverse
        let last_target = self.prev_attack[j] as f32;
        let last_target = if sc.allies == sc.enemies { last_target * (1.0 / max_action) } else { last_target / max_action };
        f[0] = self.health[j] / HEALTH[tj];
        // XLA turns the division by i's (broadcast) sight range into a product with its inverse
        let inv_sight = 1.0 / sight;
        f[1] = (self.pos[j][0] - self.pos[i][0]) * inv_sight;
        f[2] = (self.pos[j][1] - self.pos[i][1]) * inv_sight;
        f[3] = self.prev_move[j][0];
        f[4] = self.prev_move[j][1];
        f[5] = last_target;
        f[6] = (self.cooldown[j] / WEAPON_COOLDOWN[tj]).clamp(0.0, 1.0);
        f[7 + tj] = 1.0;
    }

    /// Unit i's own features into `f` (OWN_FEATURES,), zeros if dead.
    #[inline(always)]
    fn observe_own(&self, sc: &Scenario, i: usize, f: &mut [f32]) {
        f.fill(0.0);
        if !self.alive[i] {
            return;
        }
        let t = sc.unit_type(i);
        f[0] = self.health[i] / HEALTH[t];
        f[1] = self.pos[i][0] / MAP_SIZE;
        f[2] = self.pos[i][1] / MAP_SIZE;
        f[3] = (self.cooldown[i] / WEAPON_COOLDOWN[t]).clamp(0.0, 1.0);
        f[4 + t] = 1.0;
    }

    /// The unit jaxmarl's unit_list observation of unit i shows in slot j (0..U−1): for an ally
    /// every other unit in index order; for an enemy the others in reverse (its team first).
    fn slot_unit(sc: &Scenario, i: usize, j: usize) -> usize {
        if i < sc.allies {
            if j < i {
                j
            } else {
                j + 1
            }
        } else {
            let r = sc.units() - 1 - j;
            if r > i {
                r
            } else {
                r - 1
            }
        }
    }

    /// Unit i's unit_list observation into `obs` (obs_dim,).
    #[inline(always)]
    pub fn observe(&self, sc: &Scenario, i: usize, obs: &mut [f32]) {
        let (others, own) = obs.split_at_mut(UNIT_FEATURES * (sc.units() - 1));
        for (j, f) in others.chunks_exact_mut(UNIT_FEATURES).enumerate() {
            self.observe_unit(sc, i, Self::slot_unit(sc, i, j), f);
        }
        self.observe_own(sc, i, own);
    }

    /// jaxmarl's `get_world_state` into `state` (12·U,): per unit health fraction, x, y,
    /// cooldown (seconds, unclipped) and unit type if alive (else zeros), then every unit's team
    /// (0 ally, 1 enemy) and type index.
    #[inline(always)]
    pub fn world_state(&self, sc: &Scenario, state: &mut [f32]) {
        let u = sc.units();
        let (units, rest) = state.split_at_mut(OWN_FEATURES * u);
        for (i, f) in units.chunks_exact_mut(OWN_FEATURES).enumerate() {
            f.fill(0.0);
            if self.alive[i] {
                let t = sc.unit_type(i);
                f[0] = self.health[i] / HEALTH[t];
                f[1] = self.pos[i][0];
                f[2] = self.pos[i][1];
                f[3] = self.cooldown[i];
                f[4 + t] = 1.0;
            }
        }
        let (teams, types) = rest.split_at_mut(u);
        for i in 0..u {
            teams[i] = if i < sc.allies { 0.0 } else { 1.0 };
            types[i] = sc.unit_types[i] as f32;
        }
    }

    /// Every enemy unit is dead: the allies won, unless they are all dead too (a draw).
    pub fn enemies_dead(&self, sc: &Scenario) -> bool {
        self.alive[sc.allies..].iter().all(|a| !a)
    }
    pub fn allies_dead(&self, sc: &Scenario) -> bool {
        self.alive[..sc.allies].iter().all(|a| !a)
    }
    /// The battle is over (a team is dead): a terminal state, unlike the time limit.
    pub fn battle_over(&self, sc: &Scenario) -> bool {
        self.enemies_dead(sc) || self.allies_dead(sc)
    }
    /// The allies won: every enemy dead, an ally alive.
    pub fn won(&self, sc: &Scenario) -> bool {
        self.enemies_dead(sc) && !self.allies_dead(sc)
    }
}

/// Buffers one battle's step reuses.
#[derive(Clone, Debug, Default)]
pub struct Scratch {
    obs: Vec<f32>,
    targets: Vec<[f32; 2]>,
    weights: Vec<f32>,
    shootable: Vec<bool>,
    cumsum: Vec<f32>,
    health_before: Vec<f32>,
    new_pos: Vec<[f32; 2]>,
    attacked: Vec<usize>,
    health_diff: Vec<f32>,
    cooldown_diff: Vec<f32>,
    moves: Vec<[f32; 2]>,
    attacks: Vec<i32>,
}

/// What one env step of one battle gives.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StepOutcome {
    /// the allies' reward (every ally gets the team's)
    pub reward: f32,
    /// the episode ended on this step (a finished battle or the time limit)
    pub done: bool,
    /// a team is dead: the end is a terminal state
    pub battle_over: bool,
    /// every enemy dead and an ally alive
    pub won: bool,
}

/// The first index of the largest value (jnp.argmax on NaN-free values).
#[inline(always)]
fn argmax(values: impl Iterator<Item = f32>) -> usize {
    let mut best = (0, f32::NEG_INFINITY);
    for (i, v) in values.enumerate() {
        if v > best.1 {
            best = (i, v);
        }
    }
    best.0
}

/// jaxmarl's heuristic enemy (`create_heuristic_policy(env, 1, shoot=True, attack_mode="closest")`)
/// on its unit_list observation `obs`: shoot the last target while it stays shootable, else the
/// closest shootable ally; with none in range, walk towards a visible ally drawn uniformly
/// (jax.random.choice on the first half of `key`) or, seeing none, towards its start position
/// mirrored through the map's centre. Positions are read back from the observation as it does
/// (scaled by the sight range and the map size).
#[inline(always)]
fn heuristic_action(sc: &Scenario, obs: &[f32], key: Key, memory: &mut EnemyMemory, s: &mut Scratch) -> i32 {
    let (f, moves) = (UNIT_FEATURES, MOVE_ACTIONS as i32);
    let own = (sc.units() - 1) * f;
    let first = (sc.enemies - 1) * f;
    let unit_type = obs[obs.len() - UNIT_TYPES..].iter().position(|&b| b != 0.0).unwrap_or(0);
    let is_initial = memory.default_target == [0.0, 0.0] && memory.last_attacked == -1;
    let (range, sight) = (ATTACK_RANGE[unit_type], SIGHT_RANGE[unit_type]);
    let own_pos = [obs[own + 1] * MAP_SIZE, obs[own + 2] * MAP_SIZE];
    s.targets.clear();
    s.weights.clear();
    let mut closest = (0usize, f32::INFINITY);
    let shootable = &mut s.shootable;
    shootable.clear();
    shootable.resize(sc.allies, false);
    for (k, shoot) in shootable.iter_mut().enumerate() {
        let g = first + k * f;
        let rel = [obs[g + 1] * sight, obs[g + 2] * sight];
        let visible = obs[g] > 0.0;
        let dist = norm(rel[0], rel[1]);
        *shoot = dist < range && visible;
        let masked = if *shoot { dist } else { norm(MAP_SIZE, MAP_SIZE) };
        if masked < closest.1 {
            closest = (k, masked);
        }
        s.targets.push([rel[0] + own_pos[0], rel[1] + own_pos[1]]);
        s.weights.push(if visible { 1.0 } else { 0.0 });
    }
    let last = memory.last_attacked;
    let attacked = if last != -1 && shootable[last as usize] { last as usize } else { closest.0 };
    memory.last_attacked = if shootable[attacked] { attacked as i32 } else { -1 };
    if is_initial {
        // the start position rotated 180° about the centre: (−1 0; 0 −1)·(p − c) + c
        let centre = MAP_SIZE / 2.0;
        memory.default_target = [-(own_pos[0] - centre) + centre, -(own_pos[1] - centre) + centre];
    }
    let seen = s.weights.iter().filter(|&&w| w > 0.0).count();
    let target = if seen > 0 {
        // p = visible / count(visible), as float32
        let n = seen as f32;
        s.weights.iter_mut().for_each(|w| *w /= n);
        let [choice_key, _attack_key] = jax_random::split::<2>(key);
        s.targets[jax_random::choice_index(choice_key, &s.weights, &mut s.cumsum).min(sc.allies - 1)]
    } else {
        memory.default_target
    };
    if shootable.iter().any(|&x| x) {
        return attacked as i32 + moves;
    }
    let v = [target[0] - own_pos[0], target[1] - own_pos[1]];
    // (0, 1), (1, 0), (0, −1), (−1, 0) · v
    argmax([v[1], v[0], -v[1], -v[0]].into_iter()) as i32
}

impl World {
    /// jaxmarl's `_world_step` on the decoded actions (every unit reads the state before it):
    /// moves, attacks (damage summed per target, health floored at 0) and cooldowns; unit u's
    /// cooldown jitter is U(−dt, 2dt) from split(key, U)[u].
    #[inline(always)]
    fn world_step(&mut self, sc: &Scenario, key: Key, s: &mut Scratch) {
        let u = sc.units();
        let dt = TIME_PER_STEP;
        s.new_pos.clear();
        s.attacked.clear();
        s.health_diff.clear();
        s.cooldown_diff.clear();
        for i in 0..u {
            let t = sc.unit_type(i);
            let (mv, attack) = (s.moves[i], s.attacks[i]);
            let p = self.pos[i];
            let step = |c: usize| (mv[c] * VELOCITY[t]).mul_add(dt, p[c]).min(MAP_SIZE).max(0.0);
            s.new_pos.push(if self.alive[i] { [step(0), step(1)] } else { p });
            // an ally's attack 5 + k aims at enemy k; an enemy's at ally n_allies − 1 − k (the
            // order it observes them in); no attack (or one past the other team) aims at itself,
            // which never hits
            let k = (attack as usize).wrapping_sub(MOVE_ACTIONS);
            let target = match (attack >= MOVE_ACTIONS as i32, i < sc.allies) {
                (true, true) if k < sc.enemies => sc.allies + k,
                (true, false) if k < sc.allies => sc.allies - 1 - k,
                _ => i,
            };
            let valid = target != i
                && self.alive[i]
                && self.alive[target]
                && distance(self.pos[i], self.pos[target]) < ATTACK_RANGE[t]
                && self.cooldown[i] <= 0.0;
            let jitter = jax_random::uniform(jax_random::split_nth(key, i as u64), 0, -dt, 2.0 * dt);
            let cooldown = WEAPON_COOLDOWN[t] + jitter;
            s.attacked.push(target);
            s.health_diff.push(if valid { -DAMAGE[t] } else { 0.0 });
            s.cooldown_diff.push(if valid { cooldown - self.cooldown[i] } else { -dt });
        }
        for i in 0..u {
            self.health[s.attacked[i]] += s.health_diff[i];
        }
        for i in 0..u {
            self.health[i] = self.health[i].max(0.0);
            self.cooldown[i] += s.cooldown_diff[i];
        }
        self.pos.copy_from_slice(&s.new_pos);
    }

    /// Walls cause death: a unit at x or y <= 0 or >= 32 gets health 0; then alive = health > 0.
    #[inline(always)]
    fn kill_at_walls_and_update_alive(&mut self) {
        for (p, h) in self.pos.iter().zip(self.health.iter_mut()) {
            if p.iter().any(|&c| c <= 0.0 || c >= MAP_SIZE) {
                *h = 0.0;
            }
        }
        for (a, h) in self.alive.iter_mut().zip(&self.health) {
            *a = *h > 0.0;
        }
    }

    /// jaxmarl's `_push_units_away` (firmness 1): alive unit i moves by
    /// Σ_j (p_i − p_j)·relu((r_i + r_j)/(|p_i − p_j| + [i = j] + 1e−6) − 1) / 2 over alive j,
    /// summed in j order with fused multiply-adds, |p_i − p_j| as [`norm`] computes it (XLA's
    /// kernels, scalar or vector, on every map below [`YNN_UNITS`] units; from there on
    /// YNNPACK's, without the fused square); dead units stay.
    #[inline(always)]
    fn push_units_away(&mut self, sc: &Scenario) {
        let u = sc.units();
        let old = self.pos.clone();
        for i in 0..u {
            if !self.alive[i] {
                continue;
            }
            let ri = RADIUS[sc.unit_type(i)];
            let mut acc = [0.0f32; 2];
            for j in 0..u {
                if !self.alive[j] {
                    continue;
                }
                let d = [old[i][0] - old[j][0], old[i][1] - old[j][1]];
                let norm = if u >= YNN_UNITS { (d[0] * d[0] + d[1] * d[1]).sqrt() } else { norm(d[0], d[1]) };
                let dist = norm + if i == j { 1.0 } else { 0.0 } + 1e-6;
                let overlap = ((ri + RADIUS[sc.unit_type(j)]) / dist - 1.0).max(0.0);
                acc[0] = d[0].mul_add(overlap, acc[0]);
                acc[1] = d[1].mul_add(overlap, acc[1]);
            }
            self.pos[i] = [old[i][0] + acc[0] / 2.0, old[i][1] + acc[1] / 2.0];
        }
    }

    /// Every unit's action: the allies' given ones, the enemies' from the heuristic on their
    /// observations of the current state, then decoded into `s.moves`, `s.attacks`.
    #[inline(always)]
    fn decide(&mut self, sc: &Scenario, ally_actions: &[i64], enemy_key: Key, s: &mut Scratch) {
        s.moves.clear();
        s.attacks.clear();
        for &a in ally_actions {
            let (mv, attack) = decode(a as i32, sc.allies);
            s.moves.push(mv);
            s.attacks.push(attack);
        }
        let mut obs = std::mem::take(&mut s.obs);
        obs.resize(sc.obs_dim(), 0.0);
        for e in 0..sc.enemies {
            self.observe(sc, sc.allies + e, &mut obs);
            let mut memory = self.memory[e].clone();
            let action = heuristic_action(sc, &obs, jax_random::split_nth(enemy_key, e as u64), &mut memory, s);
            self.memory[e] = memory;
            let (mv, attack) = decode(action, sc.enemies);
            s.moves.push(mv);
            s.attacks.push(attack);
        }
        s.obs = obs;
    }

    /// One env step of a running battle with the allies' `ally_actions` (n_allies,) in
    /// [0, K) (unchecked here: [`SmaxBatch::step`] checks): jaxmarl's `step_env` with the next
    /// key of the episode's stream.
    pub fn step(&mut self, sc: &Scenario, ally_actions: &[i64], s: &mut Scratch) -> StepOutcome {
        step_world(self, sc, ally_actions, s)
    }

    /// [`World::step`]'s body, built twice by `step_world` (with and without FMA).
    #[inline(always)]
    fn step_body(&mut self, sc: &Scenario, ally_actions: &[i64], s: &mut Scratch) -> StepOutcome {
        let [key, k] = jax_random::split::<2>(self.key);
        self.key = key;
        let [mut step_key, enemy_key] = jax_random::split::<2>(k);
        self.decide(sc, ally_actions, enemy_key, s);
        s.health_before.clone_from(&self.health);
        for _ in 0..WORLD_STEPS {
            let [next, world_key] = jax_random::split::<2>(step_key);
            step_key = next;
            self.world_step(sc, world_key, s);
            self.kill_at_walls_and_update_alive();
            self.push_units_away(sc);
        }
        self.prev_move.copy_from_slice(&s.moves);
        self.prev_attack.copy_from_slice(&s.attacks);
        let battle_over = self.battle_over(sc);
        self.done = battle_over || self.step >= MAX_STEPS;
        self.step += 1;
        let mut decrease = 0.0f32;
        for e in sc.allies..sc.units() {
            decrease += (self.health[e] - s.health_before[e]) / HEALTH[sc.unit_type(e)];
        }
        let bonus = if self.won(sc) { WON_BATTLE_BONUS } else { 0.0 };
        // XLA divides by the constant team size as a product with its inverse
        StepOutcome { reward: decrease.abs() * (1.0 / sc.enemies as f32) + bonus, done: self.done, battle_over, won: self.won(sc) }
    }
}

// The battle's entry points, compiled with FMA where the CPU has it (`fma_dispatch`): SMAX's
// norms, moves, pushes and cooldown draws are fused multiply-adds, as XLA computes them.
fma_dispatch!(fn reset_world(sc: &Scenario, seed: u32) -> World => World::reset_body);
fma_dispatch!(fn step_world(w: &mut World, sc: &Scenario, ally_actions: &[i64], s: &mut Scratch) -> StepOutcome => World::step_body);
fma_dispatch!(fn observe_world(w: &World, sc: &Scenario, obs: &mut [f32], state: &mut [f32], avail: &mut [bool]) -> () => observe_world_body);
fma_dispatch!(fn first_unavailable(w: &World, sc: &Scenario, actions: &[i64], avail: &mut [bool]) -> Option<usize> => first_unavailable_body);

/// One battle's allies' observations (n_allies, obs_dim), its world state and the allies' available
/// actions (n_allies, K).
#[inline(always)]
fn observe_world_body(w: &World, sc: &Scenario, obs: &mut [f32], state: &mut [f32], avail: &mut [bool]) {
    let (d, k) = (sc.obs_dim(), sc.ally_actions());
    for i in 0..sc.allies {
        w.observe(sc, i, &mut obs[i * d..(i + 1) * d]);
        w.avail(sc, i, &mut avail[i * k..(i + 1) * k]);
    }
    w.world_state(sc, state);
}

/// The first ally whose action in `actions` (n_allies,) is not available to it; `avail` (K,)
/// is scratch.
#[inline(always)]
fn first_unavailable_body(w: &World, sc: &Scenario, actions: &[i64], avail: &mut [bool]) -> Option<usize> {
    actions.iter().enumerate().position(|(i, &action)| {
        w.avail(sc, i, avail);
        !avail[action as usize]
    })
}

/// Battles handled by one task: a battle step is a few µs on the small maps.
pub const ENVS_PER_TASK: usize = 4;

/// The most battles one batch holds (each is a few KiB on the largest map).
pub const MAX_ENVS: usize = 1 << 20;

/// Where [`SmaxBatch::step`] writes: one entry per env.
pub struct StepOut<'a> {
    /// (N,) the allies' reward (0 for an env whose episode had ended before)
    pub reward: &'a mut [f32],
    /// (N,) the episode is over (after this step or before it)
    pub done: &'a mut [bool],
    /// (N,) a team is dead
    pub battle_over: &'a mut [bool],
    /// (N,) every enemy dead, an ally alive
    pub won: &'a mut [bool],
}

/// Where [`SmaxBatch::observe`] writes.
pub struct ObserveOut<'a> {
    /// (N, n_allies, obs_dim)
    pub obs: &'a mut [f32],
    /// (N, 12·U)
    pub world_state: &'a mut [f32],
    /// (N, n_allies, K)
    pub avail: &'a mut [bool],
}

/// N battles of one map in lockstep.
pub struct SmaxBatch {
    pub scenario: Scenario,
    worlds: Vec<World>,
    scratch: Vec<Scratch>,
}

impl SmaxBatch {
    /// `n_envs` battles of `map` (any name of [`map_names`]), each reset from seed 0.
    pub fn new(map: &str, n_envs: usize) -> Result<Self> {
        let scenario = Scenario::new(map)?;
        if n_envs == 0 || n_envs > MAX_ENVS {
            return Err(KernelError::Value(format!("n_envs: expected 1 to {MAX_ENVS} envs, got {n_envs}")));
        }
        let world = World::reset(&scenario, 0);
        let mut worlds = Vec::new();
        worlds.try_reserve_exact(n_envs).map_err(|_| KernelError::Alloc(format!("n_envs = {n_envs}: cannot allocate the battles")))?;
        worlds.resize(n_envs, world);
        Ok(Self { scenario, worlds, scratch: vec![Scratch::default(); n_envs.div_ceil(ENVS_PER_TASK)] })
    }

    pub fn n_envs(&self) -> usize {
        self.worlds.len()
    }

    /// The battles (read only).
    pub fn worlds(&self) -> &[World] {
        &self.worlds
    }

    /// Starts N episodes: env e from `seeds[e]` in [0, 2^32) (jaxmarl's reset of
    /// PRNGKey(seed)'s second split, see [`World::reset`]).
    pub fn reset(&mut self, seeds: &[i64]) -> Result<()> {
        self.reset_where(seeds, None)
    }

    /// Restarts the envs where `mask` (N,) is true (all of them if `mask` is None), env e from
    /// `seeds[e]` as in [`SmaxBatch::reset`]; the others keep their battles. Every seed must be in
    /// range, used or not. Checked before anything changes.
    pub fn reset_where(&mut self, seeds: &[i64], mask: Option<&[bool]>) -> Result<()> {
        let n = self.n_envs();
        check_len("seeds", seeds.len(), n)?;
        if let Some(m) = mask {
            check_len("mask", m.len(), n)?;
        }
        if let Some(s) = seeds.iter().find(|&&s| !(0..=u32::MAX as i64).contains(&s)) {
            return Err(KernelError::Value(format!("seeds: expected seeds in [0, 2**32 - 1], got {s}")));
        }
        let sc = &self.scenario;
        let all = [true; ENVS_PER_TASK];
        let masks: Vec<&[bool]> = match mask {
            Some(m) => m.chunks(ENVS_PER_TASK).collect(),
            None => seeds.chunks(ENVS_PER_TASK).map(|c| &all[..c.len()]).collect(),
        };
        let mut items: Vec<_> = self.worlds.chunks_mut(ENVS_PER_TASK).zip(seeds.chunks(ENVS_PER_TASK)).zip(masks).collect();
        items.shrink_to_fit();
        for_each_item_set(items, |_, ((worlds, seeds), mask)| {
            for ((w, &seed), _) in worlds.iter_mut().zip(seeds).zip(mask).filter(|(_, &m)| m) {
                *w = World::reset(sc, seed as u32);
            }
        });
        Ok(())
    }

    /// Checks `actions` (N, n_allies): every action in [0, K), and, if `check_avail`, available
    /// to its ally in a running episode. Nothing is changed.
    fn check_actions(&self, actions: &[i64], check_avail: bool) -> Result<()> {
        let sc = &self.scenario;
        let (na, k) = (sc.allies, sc.ally_actions());
        check_len("actions", actions.len(), self.n_envs() * na)?;
        if let Some(i) = actions.iter().position(|&a| a < 0 || a >= k as i64) {
            return Err(KernelError::Value(format!(
                "actions: action indices must be in [0, {k}), got {} (env {}, agent {})",
                actions[i],
                i / na,
                i % na
            )));
        }
        if !check_avail {
            return Ok(());
        }
        let mut avail = vec![false; k];
        for (e, (w, a)) in self.worlds.iter().zip(actions.chunks_exact(na)).enumerate().filter(|(_, (w, _))| !w.done) {
            if let Some(i) = first_unavailable(w, sc, a, &mut avail) {
                return Err(KernelError::Value(format!("actions: action {} of agent {i} in env {e} is not available (see avail)", a[i])));
            }
        }
        Ok(())
    }

    /// One env step of every running episode with the allies' `actions` (N, n_allies) int64;
    /// an episode that has ended ignores its actions and reports reward 0. Checked before
    /// anything changes (see `check_actions`).
    pub fn step(&mut self, actions: &[i64], check_avail: bool, out: StepOut<'_>) -> Result<()> {
        let n = self.n_envs();
        self.check_actions(actions, check_avail)?;
        check_len("reward", out.reward.len(), n)?;
        check_len("done", out.done.len(), n)?;
        check_len("battle_over", out.battle_over.len(), n)?;
        check_len("won", out.won.len(), n)?;
        let sc = &self.scenario;
        let na = sc.allies;
        let items: Vec<_> =
            self.worlds.chunks_mut(ENVS_PER_TASK).zip(self.scratch.iter_mut()).zip(actions.chunks(ENVS_PER_TASK * na)).collect();
        let outcomes = for_each_item_set(items, |_, ((worlds, scratch), actions)| {
            let step = |(w, a): (&mut World, &[i64])| {
                if w.done {
                    StepOutcome { reward: 0.0, done: true, battle_over: w.battle_over(sc), won: w.won(sc) }
                } else {
                    w.step(sc, a, scratch)
                }
            };
            worlds.iter_mut().zip(actions.chunks_exact(na)).map(step).collect::<Vec<_>>()
        });
        for (e, o) in outcomes.into_iter().flatten().enumerate() {
            out.reward[e] = o.reward;
            out.done[e] = o.done;
            out.battle_over[e] = o.battle_over;
            out.won[e] = o.won;
        }
        Ok(())
    }

    /// The allies' observations, the world state and the allies' available actions of every
    /// env's current state.
    pub fn observe(&self, out: ObserveOut<'_>) -> Result<()> {
        let sc = &self.scenario;
        let (n, na, d, k, s) = (self.n_envs(), sc.allies, sc.obs_dim(), sc.ally_actions(), sc.state_dim());
        check_len("obs", out.obs.len(), n * na * d)?;
        check_len("world_state", out.world_state.len(), n * s)?;
        check_len("avail", out.avail.len(), n * na * k)?;
        let items: Vec<_> = self
            .worlds
            .chunks(ENVS_PER_TASK)
            .zip(out.obs.chunks_mut(ENVS_PER_TASK * na * d))
            .zip(out.world_state.chunks_mut(ENVS_PER_TASK * s))
            .zip(out.avail.chunks_mut(ENVS_PER_TASK * na * k))
            .collect();
        for_each_item_set(items, |_, (((worlds, obs), state), avail)| {
            for (((w, obs), state), avail) in
                worlds.iter().zip(obs.chunks_exact_mut(na * d)).zip(state.chunks_exact_mut(s)).zip(avail.chunks_exact_mut(na * k))
            {
                observe_world(w, sc, obs, state, avail);
            }
        });
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 3m battle from seed 0 with every unit placed by hand, far from each other and the walls.
    fn placed(positions: &[[f32; 2]]) -> (Scenario, World) {
        let sc = Scenario::new("3m").unwrap();
        let mut w = World::reset(&sc, 0);
        w.pos.copy_from_slice(positions);
        (sc, w)
    }

    const APART: [[f32; 2]; 6] = [[4.0, 4.0], [4.0, 28.0], [10.0, 16.0], [28.0, 4.0], [28.0, 28.0], [22.0, 16.0]];

    #[test]
    fn the_map_table_is_jaxmarls() {
        assert_eq!(map_names().count(), 11);
        let sc = Scenario::new("3m").unwrap();
        // 13 features of each of the 5 others + 10 own; 12 per unit; 3 enemies + 5 moves
        assert_eq!((sc.obs_dim(), sc.state_dim(), sc.ally_actions(), sc.enemy_actions()), (75, 72, 8, 8));
        let sc = Scenario::new("6h_vs_8z").unwrap();
        assert_eq!((sc.allies, sc.enemies, sc.unit_type(0), sc.unit_type(6)), (6, 8, 5, 3));
        assert_eq!(Scenario::new("3s_vs_5z").unwrap().unit_types, vec![2, 2, 2, 3, 3, 3, 3, 3]);
        let err = Scenario::new("MMM2").unwrap_err().to_string();
        assert!(err.starts_with("unknown SMAX map \"MMM2\"; valid maps: 3m, 2s3z, 25m"), "{err}");
    }

    #[test]
    fn moves_decode_to_jaxs_rotated_vectors() {
        // jaxmarl's _decode_discrete_actions under jax 0.10.2 (CPU), as bits
        let jax = [[2992241316u32, 1065353215], [1065353215, 2992241316], [844757668, 3212836863], [3212836863, 844757668]];
        for (a, bits) in jax.iter().enumerate() {
            let (v, attack) = decode(a as i32, 3);
            assert_eq!([v[0].to_bits(), v[1].to_bits()], *bits, "action {a}");
            assert_eq!(attack, 0);
        }
        // a team of 8 or more: east is (0.99999994, 0) exactly
        assert_eq!(decode(1, 8).0.map(f32::to_bits), [1065353215, 0]);
        assert_eq!(decode(4, 3), ([0.0, 0.0], 0));
        assert_eq!(decode(7, 3), ([0.0, 0.0], 7));
    }

    #[test]
    fn norms_fuse_x_squared_onto_the_rounded_y_squared() {
        // jax.jit(lambda v: jnp.linalg.norm(v, axis=-1)) under jax 0.10.2 (CPU) of
        // (0.7535131, 0.53814334), as bits; y² fused onto the rounded x² gives 1064110834
        let (x, y) = (f32::from_bits(1061217852), f32::from_bits(1057604547));
        assert_eq!(norm(x, y).to_bits(), 1064110835);
    }

    #[test]
    fn observation_slots_follow_jaxmarls_order() {
        let sc = Scenario::new("3m").unwrap();
        let slots = |i| (0..5).map(|j| World::slot_unit(&sc, i, j)).collect::<Vec<_>>();
        assert_eq!(slots(0), [1, 2, 3, 4, 5]);
        assert_eq!(slots(1), [0, 2, 3, 4, 5]);
        // an enemy: its team from the last, then the allies from the last
        assert_eq!(slots(3), [5, 4, 2, 1, 0]);
        assert_eq!(slots(5), [4, 3, 2, 1, 0]);
    }

    #[test]
    fn an_attack_in_range_hits_once_per_weapon_cooldown() {
        // ally 0 at 4 of enemy 0 (marine range 5, sight 9), the others far away
        let mut pos = APART;
        pos[0] = [18.0, 16.0];
        let (sc, mut w) = placed(&pos);
        let mut avail = [false; 8];
        w.avail(&sc, 0, &mut avail);
        assert_eq!(avail, [true, true, true, true, true, false, false, true]);
        let mut s = Scratch::default();
        // ally 0 attacks enemy 2 (unit 5); allies 1, 2 stop
        let out = w.step(&sc, &[7, 4, 4], &mut s);
        // the enemy at (22, 16) shoots back: each marine is hit once in 8 world steps (0.5 s <
        // the 0.61 s cooldown minus at most 1/16 of jitter), 9 of 45
        assert_eq!(w.health[5], 36.0);
        assert_eq!(w.health[0], 36.0);
        assert!((out.reward - 9.0 / 45.0 / 3.0).abs() < 1e-7, "{out:?}");
        assert!(!out.done && !out.battle_over && !out.won);
        // the new cooldown (0.61 + U(-1/16, 1/8)) then 1/16 less per world step after it
        assert!(w.cooldown[0] > 0.61 - 1.0 / 16.0 - 7.0 / 16.0 - 1e-6 && w.cooldown[0] < 0.61 + 1.0 / 8.0 - 7.0 / 16.0 + 1e-6);
        // units that never shot: 8 world steps of −1/16
        assert_eq!(w.cooldown[1], -0.5);
        assert_eq!(w.prev_attack[..3], [7, 0, 0]);
        assert_eq!(w.step, 1);
    }

    #[test]
    fn walls_kill_and_the_dead_stay_put() {
        let mut pos = APART;
        pos[1] = [0.5, 28.0];
        let (sc, mut w) = placed(&pos);
        let mut s = Scratch::default();
        // west at 3.15·(1/16) per world step: x reaches 0 within the 8 world steps
        w.step(&sc, &[4, 3, 4], &mut s);
        assert!(!w.alive[1] && w.health[1] == 0.0);
        assert_eq!(w.pos[1][0], 0.0);
        let mut avail = [false; 8];
        w.avail(&sc, 1, &mut avail);
        assert_eq!(avail, [false, false, false, false, true, false, false, false]);
        let mut obs = vec![1.0; sc.obs_dim()];
        w.observe(&sc, 1, &mut obs);
        assert!(obs.iter().all(|&x| x == 0.0));
        let before = w.pos[1];
        w.step(&sc, &[4, 0, 4], &mut s);
        assert_eq!(w.pos[1], before);
    }

    #[test]
    fn overlapping_units_are_pushed_apart() {
        // two marines (r = 0.375) 0.5 apart on x: overlap 0.75/(0.5 + 1e-6) − 1, each moves half
        // of 0.5·overlap away from the other
        let mut pos = APART;
        pos[0] = [10.0, 10.0];
        pos[1] = [10.5, 10.0];
        let (sc, mut w) = placed(&pos);
        w.push_units_away(&sc);
        let overlap = 0.75f64 / (0.5 + 1e-6) - 1.0;
        let shift = 0.5 * overlap / 2.0;
        assert!((w.pos[0][0] as f64 - (10.0 - shift)).abs() < 1e-6, "{:?}", w.pos[0]);
        assert!((w.pos[1][0] as f64 - (10.5 + shift)).abs() < 1e-6, "{:?}", w.pos[1]);
        assert_eq!((w.pos[0][1], w.pos[2]), (10.0, APART[2]));
    }

    #[test]
    fn the_heuristic_shoots_the_closest_ally_in_range() {
        // enemy 0 (unit 3) at (20, 16): ally 2 at 3 of it, ally 0 at 4: it attacks ally 2,
        // which it observes as its opponent 0 (the allies from the last): action 5 + 0
        let mut pos = APART;
        pos[3] = [20.0, 16.0];
        pos[2] = [17.0, 16.0];
        pos[0] = [20.0, 20.0];
        pos[5] = [28.0, 10.0];
        let (sc, mut w) = placed(&pos);
        let mut s = Scratch::default();
        w.decide(&sc, &[4, 4, 4], [1, 2], &mut s);
        assert_eq!(s.attacks[3], MOVE_ACTIONS as i32);
        assert_eq!(w.memory[0].last_attacked, 0);
        // enemy 2 (unit 5) sees nobody: it heads for its position mirrored through the centre,
        // (28, 10) -> (4, 22): mostly west
        assert_eq!(s.attacks[5], 0);
        assert_eq!(w.memory[2].default_target, [4.0, 22.0]);
        assert_eq!(s.moves[5], decode(3, 3).0);
    }

    #[test]
    fn winning_ends_the_battle_with_the_bonus() {
        let (sc, mut w) = placed(&APART);
        w.health[3..].copy_from_slice(&[0.0, 0.0, 9.0]);
        w.alive[3..].copy_from_slice(&[false, false, true]);
        w.pos[0] = [18.0, 16.0]; // 4 from the last enemy at (22, 16)
        let mut s = Scratch::default();
        let out = w.step(&sc, &[7, 4, 4], &mut s);
        assert!(out.done && out.battle_over && out.won);
        assert!((out.reward - (9.0 / 45.0 / 3.0 + 1.0)).abs() < 1e-6, "{out:?}");
    }

    #[test]
    fn the_time_limit_ends_step_101() {
        // jaxmarl compares the step count before the step with max_steps = 100
        let (sc, mut w) = placed(&APART);
        let mut s = Scratch::default();
        w.step = MAX_STEPS - 1;
        let out = w.step(&sc, &[4, 4, 4], &mut s);
        assert!(!out.done && w.step == MAX_STEPS);
        w.pos.copy_from_slice(&APART);
        let out = w.step(&sc, &[4, 4, 4], &mut s);
        assert!(out.done && !out.battle_over && !out.won && w.step as usize == EPISODE_LIMIT);
    }

    #[test]
    fn bad_actions_are_errors_before_any_change() {
        let mut b = SmaxBatch::new("3m", 2).unwrap();
        b.reset(&[1, 2]).unwrap();
        let before = b.worlds().to_vec();
        let (mut r, mut d, mut o, mut won) = ([0.0f32; 2], [false; 2], [false; 2], [false; 2]);
        let mut run = |b: &mut SmaxBatch, a: &[i64], check| {
            b.step(a, check, StepOut { reward: &mut r, done: &mut d, battle_over: &mut o, won: &mut won })
        };
        let err = run(&mut b, &[0, 1, 2, 3, 4, 8], true).unwrap_err().to_string();
        assert_eq!(err, "actions: action indices must be in [0, 8), got 8 (env 1, agent 2)");
        // at the start every enemy is ~16 away: no attack is available
        let err = run(&mut b, &[0, 1, 2, 3, 4, 5], true).unwrap_err().to_string();
        assert_eq!(err, "actions: action 5 of agent 2 in env 1 is not available (see avail)");
        assert!(run(&mut b, &[0, 1], true).is_err());
        assert_eq!(b.worlds(), &before[..]);
        assert!(b.reset(&[-1, 0]).is_err() && b.reset(&[0, 1 << 32]).is_err() && b.reset(&[0]).is_err());
        assert!(SmaxBatch::new("3m", 0).is_err() && SmaxBatch::new("3m", MAX_ENVS + 1).is_err());
        // unchecked, jaxmarl's way: an attack out of range does nothing
        run(&mut b, &[0, 1, 2, 3, 4, 5], false).unwrap();
    }

    #[test]
    fn a_masked_reset_restarts_only_the_masked_envs() {
        let mut b = SmaxBatch::new("2s3z", 6).unwrap();
        b.reset(&[1, 2, 3, 4, 5, 6]).unwrap();
        let (mut r, mut d, mut o, mut won) = ([0.0f32; 6], [false; 6], [false; 6], [false; 6]);
        let stop = vec![4i64; 6 * b.scenario.allies];
        b.step(&stop, true, StepOut { reward: &mut r, done: &mut d, battle_over: &mut o, won: &mut won }).unwrap();
        let stepped = b.worlds().to_vec();
        let mask = [false, true, false, false, true, false];
        let seeds = [10, 20, 30, 40, 50, 60];
        b.reset_where(&seeds, Some(&mask)).unwrap();
        for e in 0..6 {
            // a restarted env is the episode of its new seed from the start: World::reset
            let want = if mask[e] { World::reset(&b.scenario, seeds[e] as u32) } else { stepped[e].clone() };
            assert_eq!(b.worlds()[e], want, "env {e}");
        }
        assert_eq!(b.worlds()[1].step, 0);
        assert_eq!(b.worlds()[0].step, 1);
        // bad mask or seed: an error, nothing changed (an unused seed out of range too)
        let before = b.worlds().to_vec();
        assert!(b.reset_where(&seeds, Some(&mask[..5])).is_err());
        assert!(b.reset_where(&[10, -1, 30, 40, 50, 60], Some(&[true, false, false, false, false, false])).is_err());
        assert_eq!(b.worlds(), &before[..]);
        // no mask: every env, as reset
        b.reset_where(&seeds, None).unwrap();
        let mut fresh = SmaxBatch::new("2s3z", 6).unwrap();
        fresh.reset(&seeds).unwrap();
        assert_eq!(b.worlds(), fresh.worlds());
    }

    #[test]
    fn an_ended_episode_ignores_its_actions() {
        let mut b = SmaxBatch::new("3m", 2).unwrap();
        b.reset(&[1, 2]).unwrap();
        b.worlds[0].done = true;
        let frozen = b.worlds[0].clone();
        let (mut r, mut d, mut o, mut won) = ([7.0f32; 2], [false; 2], [false; 2], [false; 2]);
        b.step(&[5, 6, 7, 0, 0, 0], true, StepOut { reward: &mut r, done: &mut d, battle_over: &mut o, won: &mut won }).unwrap();
        assert_eq!(b.worlds[0], frozen);
        assert_eq!((r[0], d[0]), (0.0, true));
        assert_eq!(b.worlds[1].step, 1);
    }

    #[test]
    fn the_fma_build_gives_the_baseline_builds_bits() {
        // World::reset / step and observe_world run their FMA build where the CPU has FMA
        // (fma_dispatch); the *_body functions called here are this test's own baseline build of
        // the same code. Random available actions, a new battle whenever one ends; every float
        // compared by its shortest round-trip text (bit for bit, the sign of zero too).
        // under Miri (no FMA detected, so both are the baseline build) 3m only, briefly
        let (steps, maps) = if cfg!(miri) { (3, vec!["3m"]) } else { (120, map_names().collect()) };
        let mut lcg = 0x2545_f491_4f6c_dd1d_u64;
        for map in maps {
            let sc = Scenario::new(map).unwrap();
            let (mut fma, mut base) = (World::reset(&sc, 1), World::reset_body(&sc, 1));
            let (mut s_fma, mut s_base) = (Scratch::default(), Scratch::default());
            let (d, k, st) = (sc.obs_dim(), sc.ally_actions(), sc.state_dim());
            let mut avail = vec![false; k];
            for t in 0..steps {
                if fma.done {
                    (fma, base) = (World::reset(&sc, t), World::reset_body(&sc, t));
                }
                assert_eq!(format!("{fma:?}"), format!("{base:?}"), "{map} before step {t}");
                let (mut obs, mut state, mut av) =
                    (vec![vec![0.0; sc.allies * d]; 2], vec![vec![0.0; st]; 2], vec![vec![false; sc.allies * k]; 2]);
                observe_world(&fma, &sc, &mut obs[0], &mut state[0], &mut av[0]);
                observe_world_body(&base, &sc, &mut obs[1], &mut state[1], &mut av[1]);
                assert_eq!(format!("{:?}", (&obs[0], &state[0], &av[0])), format!("{:?}", (&obs[1], &state[1], &av[1])), "{map} step {t}");
                let actions: Vec<i64> = (0..sc.allies)
                    .map(|i| {
                        fma.avail(&sc, i, &mut avail);
                        lcg = lcg.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
                        let options: Vec<usize> = (0..k).filter(|&a| avail[a]).collect();
                        options[(lcg >> 33) as usize % options.len()] as i64
                    })
                    .collect();
                let (a, b) = (fma.step(&sc, &actions, &mut s_fma), base.step_body(&sc, &actions, &mut s_base));
                assert_eq!(format!("{a:?}"), format!("{b:?}"), "{map} step {t}");
            }
        }
    }
}
