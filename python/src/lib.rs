//! The `dmc` Python module: dmc's library called in-process (no subprocess). Every function takes
//! the command line's flags as keyword arguments (`per_mode=[10, 0, 5]` is `--per-mode 10,0,5`)
//! and parses them with the same definitions (`dmc::options`), so defaults, checks, error
//! messages and results are the CLI's. Sampling runs with the GIL released.

use clap::{ArgAction, CommandFactory, Parser};
use dmc::options::eval::EvalCommandLine;
use dmc::options::tables::{model_json, PriorCommandLine, ScheduleCommandLine};
use dmc::options::{load_model, SampleArrays, SampleCommandLine};
use pyo3::exceptions::{PyException, PyTypeError};
use pyo3::prelude::*;
use pyo3::types::{PyByteArray, PyDict, PyList, PyTuple};

pyo3::create_exception!(
    dmc,
    DmcError,
    PyException,
    "An error of dmc's: the message is the command line's (which flag, file or tensor is wrong)."
);

fn raise(e: dmc::Error) -> PyErr {
    DmcError::new_err(e.to_string())
}

/// The command line that `kwargs` spell for the command `C`: `name=value` becomes
/// `--name value` (underscores as dashes), a list or tuple is comma-joined, `None` is left out,
/// and a switch is given for `True`. An unknown name is a `TypeError`, as Python has it.
fn command_line<C: CommandFactory>(kwargs: Option<&Bound<'_, PyDict>>) -> PyResult<Vec<String>> {
    let cmd = C::command();
    let mut argv = Vec::new();
    let Some(kwargs) = kwargs else { return Ok(argv) };
    for (key, value) in kwargs.iter() {
        let name: String = key.extract()?;
        let arg = cmd.get_arguments().find(|a| a.get_id() == name.as_str()).ok_or_else(|| {
            PyTypeError::new_err(format!("{}() got an unexpected keyword argument '{name}'", func_of(&cmd)))
        })?;
        if value.is_none() {
            continue;
        }
        let flag = format!("--{}", arg.get_long().unwrap_or(name.as_str()));
        if matches!(arg.get_action(), ArgAction::SetTrue) {
            if value.is_truthy()? {
                argv.push(flag);
            }
            continue;
        }
        let text = if value.is_instance_of::<PyList>() || value.is_instance_of::<PyTuple>() {
            let parts: Vec<String> = value
                .try_iter()?
                .map(|v| v.and_then(|v| v.str().map(|s| s.to_string())))
                .collect::<PyResult<_>>()?;
            parts.join(",")
        } else if value.is_instance_of::<pyo3::types::PyBool>() {
            return Err(PyTypeError::new_err(format!("{name} takes a value, not a bool")));
        } else {
            value.str()?.to_string()
        };
        argv.push(flag);
        argv.push(text);
    }
    Ok(argv)
}

/// `dmc sample` -> `sample`: the Python function a command stands for, for error messages.
fn func_of(cmd: &clap::Command) -> String {
    cmd.get_name().strip_prefix("dmc ").unwrap_or(cmd.get_name()).to_string()
}

/// Parse `argv` as the command `C`; clap's error (its first paragraph, before the usage line)
/// becomes one line.
fn parse<C: Parser>(argv: Vec<String>) -> PyResult<C> {
    C::try_parse_from(argv).map_err(|e| {
        let text = e.to_string();
        let first = text.split("\n\n").next().unwrap_or_default();
        let line: Vec<&str> = first.lines().map(str::trim).filter(|l| !l.is_empty()).collect();
        let line = line.join(" ");
        DmcError::new_err(line.strip_prefix("error: ").unwrap_or(&line).to_string())
    })
}

/// A JSON value as Python objects (dicts, lists, floats, ints, strings, None).
fn to_python<'py>(py: Python<'py>, v: &serde_json::Value) -> PyResult<Bound<'py, PyAny>> {
    py.import("json")?.call_method1("loads", (v.to_string(),))
}

/// A numpy array of `shape` over a copy of `values` (`dtype` in numpy's spelling).
fn array<'py, T: bytemuck::Pod>(
    py: Python<'py>,
    values: &[T],
    dtype: &str,
    shape: &[usize],
) -> PyResult<Bound<'py, PyAny>> {
    let bytes = PyByteArray::new(py, bytemuck::cast_slice(values));
    let flat = py.import("numpy")?.call_method1("frombuffer", (bytes, dtype))?;
    flat.call_method1("reshape", (PyTuple::new(py, shape)?,))
}

/// Describe a model file: `config` (the architecture), `prior` (`means [k][D]`, `sigmas`,
/// `weights`, `spec`), `normalizer` (`kind`, `shift`, `scale`: `x_norm = (x - shift) / scale`),
/// `metadata` (the file's whole `dmc` JSON), `schedule`, `prediction`, `task`, `label_names`,
/// `dim`, `modes`, `hash` and `name`. `path=None` describes the embedded toy2d model.
#[pyfunction]
#[pyo3(signature = (path=None))]
fn load(py: Python<'_>, path: Option<std::path::PathBuf>) -> PyResult<Bound<'_, PyAny>> {
    let (loaded, name) = py.detach(|| load_model(path.as_deref())).map_err(raise)?;
    to_python(py, &model_json(&loaded, &name))
}

/// Sample trajectories, as `dmc sample` does, into memory. Keyword arguments are `dmc sample`'s
/// flags (see `dmc sample --help` and the stub's signature): `model` (path; default the embedded
/// toy2d model), `mode` (an index or "all"), `n`, `per_mode` (an int or a list), `weights`,
/// `stratified`, `method`, `sampler`, `steps`, `spacing`, `eta_ddim`, `seed`, `guidance_scale`,
/// `guidance_window` ("A:B"), `guidance_iters`, `classifier`, `context` (path of a scenes file),
/// `inpaint`, `clip_x0`, `batch_size`, `backend`, `adapter`, `precision`, `cpu_kernel`, `threads`, `no_tune`.
///
/// Returns `{"samples": float32 [N, D] (data units), "modes": int64 [N], "scene": int64 [N]}`,
/// bit for bit the arrays `dmc sample` writes for the same flags. The GIL is released while the
/// chain runs. Raises `dmc.DmcError` with the CLI's message for a bad request.
#[pyfunction]
#[pyo3(signature = (**kwargs))]
fn sample<'py>(py: Python<'py>, kwargs: Option<&Bound<'py, PyDict>>) -> PyResult<Bound<'py, PyDict>> {
    let flags = parse::<SampleCommandLine>(command_line::<SampleCommandLine>(kwargs)?)?.flags;
    let run: SampleArrays = py.detach(|| flags.sample()).map_err(raise)?;
    let n = run.modes.len();
    let out = PyDict::new(py);
    out.set_item("samples", array(py, &run.samples, "float32", &[n, run.dim])?)?;
    out.set_item("modes", array(py, &run.modes, "int64", &[n])?)?;
    out.set_item("scene", array(py, &run.scene, "int64", &[n])?)?;
    Ok(out)
}

/// Build a mixture prior and its separation report, as `dmc prior --json`: keyword arguments
/// `modes`, `dim`, `delta`, `embedding`, `sigma`, `sigma_rule`, `confidence`, `seed`. Returns
/// the same object as a dict (`means`, `sigmas`, `weights`, `pairwise`, `rules`, ...).
#[pyfunction]
#[pyo3(signature = (**kwargs))]
fn prior<'py>(py: Python<'py>, kwargs: Option<&Bound<'py, PyDict>>) -> PyResult<Bound<'py, PyAny>> {
    let flags = parse::<PriorCommandLine>(command_line::<PriorCommandLine>(kwargs)?)?.flags;
    to_python(py, &flags.json().map_err(raise)?)
}

/// A noise schedule's tables, as `dmc schedule --json`: keyword arguments `train_steps`,
/// `schedule`, `steps`, `spacing`, `shift_schedule`. Returns a dict of lists indexed by t = 1..T
/// (`betas`, `alphas_cumprod`, `eta`, `shift_fraction`, `c0`, `c1`, `cmu`, `posterior_variance`),
/// the shift's schedule (`shift`) and the 1-based `timesteps`.
#[pyfunction]
#[pyo3(signature = (**kwargs))]
fn schedule<'py>(py: Python<'py>, kwargs: Option<&Bound<'py, PyDict>>) -> PyResult<Bound<'py, PyAny>> {
    let flags = parse::<ScheduleCommandLine>(command_line::<ScheduleCommandLine>(kwargs)?)?.flags;
    to_python(py, &flags.json().map_err(raise)?)
}

/// Sample every mode of a model and score it with a task, as `dmc eval --json`: keyword
/// arguments are `dmc eval`'s flags (`task` is required; `model`, `method`, `per_mode`, `steps`,
/// `sampler`, `seed`, `held_out`, `scenes`, `no_reference`, `backend`, `threads`, ...). Returns
/// the same object as a dict (`options`, `metrics`, `network_evaluations`, ...). The GIL is
/// released while it runs.
#[pyfunction]
#[pyo3(signature = (**kwargs))]
fn eval<'py>(py: Python<'py>, kwargs: Option<&Bound<'py, PyDict>>) -> PyResult<Bound<'py, PyAny>> {
    let flags = parse::<EvalCommandLine>(command_line::<EvalCommandLine>(kwargs)?)?.flags;
    let report = py.detach(|| flags.run().map(|r| r.json())).map_err(raise)?;
    to_python(py, &report)
}

/// Diffusion modal coupling: sample, evaluate and inspect dmc models from Python.
#[pymodule]
#[pyo3(name = "dmc")]
fn dmc_module(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add("DmcError", m.py().get_type::<DmcError>())?;
    m.add_function(wrap_pyfunction!(load, m)?)?;
    m.add_function(wrap_pyfunction!(sample, m)?)?;
    m.add_function(wrap_pyfunction!(prior, m)?)?;
    m.add_function(wrap_pyfunction!(schedule, m)?)?;
    m.add_function(wrap_pyfunction!(eval, m)?)?;
    Ok(())
}
