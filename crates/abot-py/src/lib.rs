//! The `abot_core._core` extension module: argument and error conversion around
//! `abot-kinematics` and `abot-codec`, nothing else.

mod array;
mod codec;
mod error;
mod fast;
mod kinematics;
mod rotation;

use pyo3::prelude::*;

/// Lets batch functions use several threads (rayon, sized by RAYON_NUM_THREADS), or not.
#[pyfunction]
fn set_parallelism(enabled: bool) {
    abot_kinematics::parallel::set_parallelism(enabled);
}

/// Whether batch functions may use several threads (False in a forked child whose parent
/// had started the pool).
#[pyfunction]
fn get_parallelism() -> bool {
    abot_kinematics::parallel::parallelism()
}

/// Registered with os.register_at_fork: a forked child must not wait on the parent's threads.
#[pyfunction]
fn _after_fork_in_child() {
    abot_kinematics::parallel::after_fork_in_child();
}

fn submodule(
    parent: &Bound<'_, PyModule>,
    name: &str,
    fill: fn(&Bound<'_, PyModule>) -> PyResult<()>,
) -> PyResult<()> {
    let py = parent.py();
    let m = PyModule::new(py, name)?;
    fill(&m)?;
    parent.add_submodule(&m)?;
    // Makes `import abot_core._core.<name>` work like a real package.
    py.import("sys")?
        .getattr("modules")?
        .set_item(format!("abot_core._core.{name}"), &m)?;
    Ok(())
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add("AbotError", py.get_type::<error::AbotError>())?;
    m.add("UrdfError", py.get_type::<error::UrdfError>())?;
    m.add_function(wrap_pyfunction!(set_parallelism, m)?)?;
    m.add_function(wrap_pyfunction!(get_parallelism, m)?)?;
    m.add_function(wrap_pyfunction!(_after_fork_in_child, m)?)?;
    submodule(m, "rotation", rotation::register)?;
    submodule(m, "kinematics", kinematics::register)?;
    submodule(m, "codec", codec::register)?;
    submodule(m, "fast", fast::register)?;
    Ok(())
}
