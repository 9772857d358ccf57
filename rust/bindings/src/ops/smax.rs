//! SMAX (JaxMARL's HeuristicEnemySMAX) natively: the `SmaxBatch` class over N battles, and
//! jax.random's threefry streams that make its episodes jaxmarl's.

use numpy::{PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use res_core_kernels::jax_random::{self, Key};
use res_core_kernels::smax;
use res_core_kernels::KernelError;

use crate::convert::{expect_shape, run, slice, view, Output};

fn value_error(e: KernelError) -> PyErr {
    PyValueError::new_err(e.to_string())
}

/// Whether a job over `envs` battles of `units` units each is worth sharing with the pool:
/// two tasks or more, and at least 8 battles of 3m's size.
fn worth_sharing_battles(envs: usize, units: usize) -> bool {
    envs.div_ceil(smax::ENVS_PER_TASK) >= 2 && envs * units >= 48
}

/// N battles of one SMAX map in lockstep (see rust/kernels/src/smax.rs).
#[pyclass(name = "SmaxBatch", module = "res_core._core")]
struct SmaxBatch {
    inner: smax::SmaxBatch,
}

#[pymethods]
impl SmaxBatch {
    #[new]
    fn new(map_name: &str, n_envs: usize) -> PyResult<Self> {
        Ok(Self { inner: smax::SmaxBatch::new(map_name, n_envs).map_err(value_error)? })
    }

    #[getter]
    fn n_envs(&self) -> usize {
        self.inner.n_envs()
    }
    #[getter]
    fn map_name(&self) -> &'static str {
        self.inner.scenario.name
    }
    #[getter]
    fn n_allies(&self) -> usize {
        self.inner.scenario.allies
    }
    #[getter]
    fn n_enemies(&self) -> usize {
        self.inner.scenario.enemies
    }
    #[getter]
    fn n_actions(&self) -> usize {
        self.inner.scenario.ally_actions()
    }
    #[getter]
    fn obs_dim(&self) -> usize {
        self.inner.scenario.obs_dim()
    }
    #[getter]
    fn state_dim(&self) -> usize {
        self.inner.scenario.state_dim()
    }
    #[getter]
    fn episode_limit(&self) -> usize {
        smax::EPISODE_LIMIT
    }
    #[getter]
    fn unit_types(&self) -> Vec<u8> {
        self.inner.scenario.unit_types.clone()
    }
    /// Each unit's weapon cooldown in seconds (its type's), allies first.
    #[getter]
    fn unit_weapon_cooldowns(&self) -> Vec<f32> {
        self.inner.scenario.unit_types.iter().map(|&t| smax::weapon_cooldown(t as usize)).collect()
    }
    #[getter]
    fn map_size(&self) -> f32 {
        smax::MAP_SIZE
    }
    #[getter]
    fn n_unit_types(&self) -> usize {
        smax::UNIT_TYPES
    }

    /// Starts one episode per env from seeds (N,) int64 in [0, 2**32 - 1]; with mask (N,) bool,
    /// only the envs where it is true (the others keep their battles).
    #[pyo3(signature = (seeds, mask=None))]
    fn reset(&mut self, py: Python<'_>, seeds: &Bound<'_, PyAny>, mask: Option<&Bound<'_, PyAny>>) -> PyResult<()> {
        let n = self.inner.n_envs();
        let v = view::<i64>(seeds, "seeds", 1)?;
        expect_shape(&v, "seeds", &[n])?;
        let s = slice(&v, "seeds")?;
        let m = match mask {
            Some(m) => Some(view::<bool>(m, "mask", 1)?),
            None => None,
        };
        if let Some(m) = &m {
            expect_shape(m, "mask", &[n])?;
        }
        let m = m.as_ref().map(|m| slice(m, "mask")).transpose()?;
        let share = worth_sharing_battles(n, self.inner.scenario.units());
        let inner = &mut self.inner;
        run(py, share, || inner.reset_where(s, m))
    }

    /// One env step: actions (N, n_allies) int64 in [0, K) (available ones if check_avail)
    /// -> (reward (N,) float32, done (N,) bool, battle_over (N,) bool, won (N,) bool).
    #[pyo3(signature = (actions, check_avail=true))]
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        actions: &Bound<'py, PyAny>,
        check_avail: bool,
    ) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>, Bound<'py, PyAny>, Bound<'py, PyAny>)> {
        let n = self.inner.n_envs();
        let v = view::<i64>(actions, "actions", 2)?;
        expect_shape(&v, "actions", &[n, self.inner.scenario.allies])?;
        let a = slice(&v, "actions")?;
        let mut reward = Output::new("SmaxBatch.step", &[n], 0.0f32)?;
        let mut done = Output::new("SmaxBatch.step", &[n], false)?;
        let mut over = Output::new("SmaxBatch.step", &[n], false)?;
        let mut won = Output::new("SmaxBatch.step", &[n], false)?;
        let share = worth_sharing_battles(n, self.inner.scenario.units());
        let inner = &mut self.inner;
        run(py, share, || {
            inner.step(a, check_avail, smax::StepOut { reward: &mut reward, done: &mut done, battle_over: &mut over, won: &mut won })
        })?;
        Ok((reward.into_any(py)?, done.into_any(py)?, over.into_any(py)?, won.into_any(py)?))
    }

    /// -> (obs (N, n_allies, obs_dim) float32, world_state (N, state_dim) float32,
    /// avail (N, n_allies, K) bool) of the current states.
    fn observe<'py>(&self, py: Python<'py>) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>, Bound<'py, PyAny>)> {
        let sc = &self.inner.scenario;
        let n = self.inner.n_envs();
        let mut obs = Output::new("SmaxBatch.observe", &[n, sc.allies, sc.obs_dim()], 0.0f32)?;
        let mut state = Output::new("SmaxBatch.observe", &[n, sc.state_dim()], 0.0f32)?;
        let mut avail = Output::new("SmaxBatch.observe", &[n, sc.allies, sc.ally_actions()], false)?;
        let share = worth_sharing_battles(n, sc.units());
        let inner = &self.inner;
        run(py, share, || inner.observe(smax::ObserveOut { obs: &mut obs, world_state: &mut state, avail: &mut avail }))?;
        Ok((obs.into_any(py)?, state.into_any(py)?, avail.into_any(py)?))
    }

    /// -> (positions (N, U, 2) float32, health (N, U) float32, alive (N, U) bool,
    /// weapon cooldowns (N, U) float32, step (N,) int64) of every unit, allies first.
    fn units<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let n = self.inner.n_envs();
        let u = self.inner.scenario.units();
        let mut pos = Output::new("SmaxBatch.units", &[n, u, 2], 0.0f32)?;
        let mut health = Output::new("SmaxBatch.units", &[n, u], 0.0f32)?;
        let mut alive = Output::new("SmaxBatch.units", &[n, u], false)?;
        let mut cooldown = Output::new("SmaxBatch.units", &[n, u], 0.0f32)?;
        let mut step = Output::new("SmaxBatch.units", &[n], 0i64)?;
        for (e, w) in self.inner.worlds().iter().enumerate() {
            for i in 0..u {
                pos[(e * u + i) * 2] = w.pos[i][0];
                pos[(e * u + i) * 2 + 1] = w.pos[i][1];
                health[e * u + i] = w.health[i];
                alive[e * u + i] = w.alive[i];
                cooldown[e * u + i] = w.cooldown[i];
            }
            step[e] = w.step as i64;
        }
        let arrays = (pos.into_any(py)?, health.into_any(py)?, alive.into_any(py)?, cooldown.into_any(py)?, step.into_any(py)?);
        Ok(arrays.into_pyobject(py)?.into_any())
    }
}

/// A key (2,) uint32 from a numpy array.
fn key_of(key: &Bound<'_, PyAny>) -> PyResult<Key> {
    let v: PyReadonlyArrayDyn<'_, u32> = view::<u32>(key, "key", 1)?;
    expect_shape(&v, "key", &[2])?;
    let s = slice(&v, "key")?;
    Ok([s[0], s[1]])
}

fn key_array<'py>(py: Python<'py>, keys: &[Key]) -> PyResult<Bound<'py, PyAny>> {
    let mut out = Output::new("jax_split", &[keys.len(), 2], 0u32)?;
    for (o, k) in out.chunks_exact_mut(2).zip(keys) {
        o.copy_from_slice(k);
    }
    out.into_any(py)
}

/// jax.random.PRNGKey(seed) for a seed in [0, 2**32 - 1] -> (2,) uint32.
#[pyfunction]
fn jax_prng_key(py: Python<'_>, seed: u32) -> PyResult<Bound<'_, PyAny>> {
    let k = jax_random::prng_key(seed);
    Ok(key_array(py, &[k])?.call_method1("reshape", (2,))?)
}

/// jax.random.split(key, num): key (2,) uint32 -> (num, 2) uint32.
#[pyfunction]
fn jax_split<'py>(py: Python<'py>, key: &Bound<'py, PyAny>, num: usize) -> PyResult<Bound<'py, PyAny>> {
    let k = key_of(key)?;
    let keys: Vec<Key> = (0..num as u64).map(|i| jax_random::split_nth(k, i)).collect();
    key_array(py, &keys)
}

/// jax.random.bits(key, (n,), uint32) -> (n,) uint32.
#[pyfunction]
fn jax_bits<'py>(py: Python<'py>, key: &Bound<'py, PyAny>, n: usize) -> PyResult<Bound<'py, PyAny>> {
    let k = key_of(key)?;
    let mut out = Output::new("jax_bits", &[n], 0u32)?;
    out.iter_mut().enumerate().for_each(|(i, o)| *o = jax_random::bits32(k, i as u64));
    out.into_any(py)
}

/// jax.random.uniform(key, (n,), float32, minval, maxval) -> (n,) float32.
#[pyfunction]
fn jax_uniform<'py>(py: Python<'py>, key: &Bound<'py, PyAny>, n: usize, minval: f32, maxval: f32) -> PyResult<Bound<'py, PyAny>> {
    let k = key_of(key)?;
    let mut out = Output::new("jax_uniform", &[n], 0.0f32)?;
    out.iter_mut().enumerate().for_each(|(i, o)| *o = jax_random::uniform(k, i as u64, minval, maxval));
    out.into_any(py)
}

/// jax.random.choice(key, len(p), p=p) (shape (), replace=True): p (n,) float32 -> an index.
#[pyfunction]
fn jax_choice(key: &Bound<'_, PyAny>, p: &Bound<'_, PyAny>) -> PyResult<usize> {
    let k = key_of(key)?;
    let v = view::<f32>(p, "p", 1)?;
    if v.shape()[0] == 0 {
        return Err(PyValueError::new_err("p: expected at least one weight"));
    }
    Ok(jax_random::choice_index(k, slice(&v, "p")?, &mut Vec::new()))
}

/// jax.random.categorical(key, logits) over one row: logits (n,) float32 -> an index.
#[pyfunction]
fn jax_categorical(key: &Bound<'_, PyAny>, logits: &Bound<'_, PyAny>) -> PyResult<usize> {
    let k = key_of(key)?;
    let v = view::<f32>(logits, "logits", 1)?;
    if v.shape()[0] == 0 {
        return Err(PyValueError::new_err("logits: expected at least one logit"));
    }
    Ok(jax_random::categorical(k, slice(&v, "logits")?))
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<SmaxBatch>()?;
    m.add("SMAX_MAPS", smax::map_names().collect::<Vec<_>>())?;
    for f in [
        wrap_pyfunction!(jax_prng_key, m)?,
        wrap_pyfunction!(jax_split, m)?,
        wrap_pyfunction!(jax_bits, m)?,
        wrap_pyfunction!(jax_uniform, m)?,
        wrap_pyfunction!(jax_choice, m)?,
        wrap_pyfunction!(jax_categorical, m)?,
    ] {
        m.add_function(f)?;
    }
    Ok(())
}
