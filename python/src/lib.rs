//! The `dmc` Python module: dmc's library called in-process (no subprocess). Every function takes
//! the command line's flags as keyword arguments (`per_mode=[10, 0, 5]` is `--per-mode 10,0,5`)
//! and parses them with the same definitions (`dmc::options`), so defaults, checks, error
//! messages and results are the CLI's. Training, sampling and evaluation run with the GIL
//! released; data and scenes may be numpy arrays, read by the same code as the CLI's files.

use clap::{ArgAction, CommandFactory, Parser};
use dmc::data::npy::NpyArray;
use dmc::data::Dataset;
use dmc::options::eval::EvalCommandLine;
use dmc::options::tables::{model_json, PriorCommandLine, ScheduleCommandLine};
use dmc::options::train::TrainCommandLine;
use dmc::options::{load_model, SampleArrays, SampleCommandLine};
use dmc::sampler::scenes_from_arrays;
use pyo3::exceptions::{PyException, PyTypeError};
use pyo3::prelude::*;
use pyo3::types::{PyByteArray, PyBytes, PyDict, PyList, PyMapping, PyTuple};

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
            // a flag of a bool value (`--balance-modes BOOL`) takes it as `true` / `false`
            if arg.get_value_parser().type_id() != std::any::TypeId::of::<bool>() {
                return Err(PyTypeError::new_err(format!("{name} takes a value, not a bool")));
            }
            if value.is_truthy()? { "true" } else { "false" }.to_string()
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

/// `value` (a numpy array, or anything `numpy.asarray` takes) as the array `name` for dmc's data
/// readers: C order, little-endian, in a type they read (float16 widened to float32, uint16 /
/// uint32 / uint64 to int64, exactly). A type they do not read is a `DmcError` naming `name`.
fn npy_array(py: Python<'_>, name: &str, value: &Bound<'_, PyAny>) -> PyResult<NpyArray> {
    let np = py.import("numpy")?;
    let a = np
        .call_method1("asarray", (value,))
        .map_err(|e| DmcError::new_err(format!("{name}: not an array ({e})")))?;
    let dtype = a.getattr("dtype")?;
    let kind: String = dtype.getattr("kind")?.extract()?;
    let size: usize = dtype.getattr("itemsize")?.extract()?;
    let target: String = match (kind.as_str(), size) {
        ("f", 4 | 8) | ("i", 1 | 2 | 4 | 8) | ("u" | "b", 1) => {
            dtype.call_method1("newbyteorder", ("<",))?.getattr("str")?.extract()?
        }
        ("f", 2) => "<f4".into(),
        ("u", 2 | 4) => "<i8".into(),
        ("u", 8) => {
            let big = a.getattr("size")?.extract::<usize>()? > 0
                && a.call_method0("max")?.extract::<u64>()? > i64::MAX as u64;
            if big {
                return Err(DmcError::new_err(format!("{name}: a uint64 value exceeds the int64 range")));
            }
            "<i8".into()
        }
        _ => {
            let shown = dtype.str()?.to_string();
            return Err(DmcError::new_err(format!(
                "{name}: dtype {shown} is not a number type dmc reads (floats, integers or bool)"
            )));
        }
    };
    let kw = PyDict::new(py);
    kw.set_item("dtype", &target)?;
    let a = np.call_method("ascontiguousarray", (a,), Some(&kw))?;
    let shape: Vec<usize> = a.getattr("shape")?.extract()?;
    let data = a.call_method0("tobytes")?.cast_into::<PyBytes>()?.as_bytes().to_vec();
    NpyArray::new(name, &target, shape, data).map_err(raise)
}

/// The arrays among `named` that are given (not `None`), converted with [`npy_array`].
fn given_arrays(
    py: Python<'_>,
    named: &[(&str, Option<&Bound<'_, PyAny>>)],
) -> PyResult<Vec<(String, NpyArray)>> {
    let mut out = Vec::new();
    for (name, value) in named {
        if let Some(v) = value.filter(|v| !v.is_none()) {
            out.push((name.to_string(), npy_array(py, name, v)?));
        }
    }
    Ok(out)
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
/// `guidance_window` ("A:B"), `guidance_iters`, `classifier`, `context`, `inpaint`, `clip_x0`,
/// `batch_size`, `backend`, `adapter`, `precision`, `cpu_kernel`, `threads`, `no_tune`.
///
/// The scenes are a `context` file (`ctx [S, M, C]`, `ctx_mask [S, M]` and / or `cond [S, C]`),
/// or the same arrays in memory: `ctx`, `ctx_mask`, `cond`, or a dict of them as `context`
/// (what `safetensors.numpy.load_file` returns), checked as a file's are; a file and arrays
/// give the same samples.
///
/// Returns `{"samples": float32 [N, D] (data units), "modes": int64 [N], "scene": int64 [N]}`,
/// bit for bit the arrays `dmc sample` writes for the same flags. The GIL is released while the
/// chain runs. Raises `dmc.DmcError` with the CLI's message for a bad request.
#[pyfunction]
#[pyo3(signature = (*, ctx=None, ctx_mask=None, cond=None, **kwargs))]
fn sample<'py>(
    py: Python<'py>,
    ctx: Option<&Bound<'py, PyAny>>,
    ctx_mask: Option<&Bound<'py, PyAny>>,
    cond: Option<&Bound<'py, PyAny>>,
    kwargs: Option<&Bound<'py, PyDict>>,
) -> PyResult<Bound<'py, PyDict>> {
    let kwargs = kwargs.map(|k| k.copy()).transpose()?;
    let mut named = [("ctx", ctx.cloned()), ("ctx_mask", ctx_mask.cloned()), ("cond", cond.cloned())];
    // `context` as a dict of arrays rather than a path
    if let Some(mapping) = kwargs.as_ref().and_then(|k| k.get_item("context").ok().flatten()) {
        if let Ok(mapping) = mapping.cast::<PyMapping>() {
            if named.iter().any(|(_, v)| v.as_ref().is_some_and(|v| !v.is_none())) {
                return Err(DmcError::new_err(
                    "give the scenes once: a context dict, or ctx / ctx_mask / cond",
                ));
            }
            for item in mapping.items()?.try_iter()? {
                let (key, value): (String, Bound<'py, PyAny>) = item?.extract()?;
                let slot = named.iter_mut().find(|(n, _)| *n == key).ok_or_else(|| {
                    DmcError::new_err(format!(
                        "context: unknown array `{key}` (scenes hold ctx, ctx_mask and cond)"
                    ))
                })?;
                slot.1 = Some(value);
            }
            kwargs.as_ref().map(|k| k.del_item("context")).transpose()?;
        }
    }
    let mut flags = parse::<SampleCommandLine>(command_line::<SampleCommandLine>(kwargs.as_ref())?)?.flags;
    let named: Vec<(&str, Option<&Bound<'py, PyAny>>)> =
        named.iter().map(|(n, v)| (*n, v.as_ref())).collect();
    let arrays = given_arrays(py, &named)?;
    if !arrays.is_empty() {
        if flags.context.is_some() {
            return Err(DmcError::new_err(
                "give the scenes once: a context file, or ctx / ctx_mask / cond arrays",
            ));
        }
        let get = |name: &str| arrays.iter().find(|(n, _)| n == name).map(|(_, a)| a);
        let scenes = scenes_from_arrays(get("ctx"), get("ctx_mask"), get("cond"), "context");
        flags.scenes = Some(scenes.map_err(raise)?);
    }
    let run: SampleArrays = py.detach(|| flags.sample()).map_err(raise)?;
    say(py, run.chain_note.as_deref())?;
    let n = run.modes.len();
    let out = PyDict::new(py);
    out.set_item("samples", array(py, &run.samples, "float32", &[n, run.dim])?)?;
    out.set_item("modes", array(py, &run.modes, "int64", &[n])?)?;
    out.set_item("scene", array(py, &run.scene, "int64", &[n])?)?;
    Ok(out)
}

/// Train a denoiser, as `dmc train` does, and write it to `output` (with its loss curve beside
/// it, `.loss.csv`). The data are arrays, `x` (float `[N, D]`) and `labels` (integer `[N]`),
/// with optional `ctx [N, M, C]`, `ctx_mask [N, M]`, `cond [N, C]` and `label_names` (one per
/// mode; k is their number, else `max(labels) + 1`), checked and read exactly as a data file's
/// tensors are; or a data file (`data`) or a built-in task (`task`). Every other keyword
/// argument is one of `dmc train`'s flags (see `dmc train --help` and the stub's signature),
/// but for `--labels K` (a label embedding for K labels), which goes by `label_embedding`.
///
/// Arrays and a file holding them give the same model, bit for bit, for the same flags and seed.
/// Progress goes to stderr as the command line prints it. Returns the object `dmc train --json`
/// prints (`output`, `model_hash`, `steps`, `final_loss`, `seconds`, `loss_csv`) and `losses`,
/// float64 `[steps]`. The GIL is released while it trains. Raises `dmc.DmcError` for bad data
/// or flags, naming the array or flag.
#[pyfunction]
#[pyo3(signature = (x=None, labels=None, *, ctx=None, ctx_mask=None, cond=None, label_names=None, **kwargs))]
#[allow(clippy::too_many_arguments)]
fn train<'py>(
    py: Python<'py>,
    x: Option<&Bound<'py, PyAny>>,
    labels: Option<&Bound<'py, PyAny>>,
    ctx: Option<&Bound<'py, PyAny>>,
    ctx_mask: Option<&Bound<'py, PyAny>>,
    cond: Option<&Bound<'py, PyAny>>,
    label_names: Option<Vec<String>>,
    kwargs: Option<&Bound<'py, PyDict>>,
) -> PyResult<Bound<'py, PyDict>> {
    // `labels` is the data: the flag `--labels K` (a label embedding) goes by `label_embedding`
    let kwargs = kwargs.map(|k| k.copy()).transpose()?;
    let embedding = match &kwargs {
        Some(k) => k.get_item("label_embedding")?.filter(|v| !v.is_none()),
        None => None,
    };
    if let Some(k) = kwargs.as_ref().filter(|k| k.contains("label_embedding").unwrap_or(false)) {
        k.del_item("label_embedding")?;
    }
    let mut argv = command_line::<TrainCommandLine>(kwargs.as_ref())?;
    if let Some(v) = embedding {
        argv.extend(["--labels".to_string(), v.str()?.to_string()]);
    }
    let flags = parse::<TrainCommandLine>(argv)?.flags;
    let arrays = given_arrays(
        py,
        &[("x", x), ("labels", labels), ("ctx", ctx), ("ctx_mask", ctx_mask), ("cond", cond)],
    )?;
    let elsewhere = flags.task.is_some() || flags.data.is_some();
    match (arrays.is_empty(), elsewhere) {
        (true, false) => {
            return Err(DmcError::new_err(
                "give the training data: x and labels arrays, data=FILE or task=NAME",
            ))
        }
        (false, true) => {
            return Err(DmcError::new_err(
                "give the training data once: x and labels arrays, or data=FILE, or task=NAME",
            ))
        }
        (true, true) if label_names.is_some() => {
            return Err(DmcError::new_err(
                "label_names names the modes of x and labels arrays (a data file or a task carries its own)",
            ))
        }
        _ => {}
    }
    let run = py
        .detach(|| {
            let data = (!arrays.is_empty()).then(|| Dataset::from_arrays(arrays, label_names)).transpose()?;
            flags.train(data, true)
        })
        .map_err(raise)?;
    eprintln!("{}", run.summary());
    let out = to_python(py, &run.json())?.cast_into::<PyDict>()?;
    out.set_item("losses", array(py, &run.losses, "float64", &[run.losses.len()])?)?;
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
    let run = py.detach(|| flags.run()).map_err(raise)?;
    say(py, run.chain_note.as_deref())?;
    to_python(py, &run.json())
}

/// A note the command line prints on stderr (the chain taken from the model's recorded
/// sampler), written to Python's `sys.stderr` so that notebooks show it too.
fn say(py: Python<'_>, note: Option<&str>) -> PyResult<()> {
    if let Some(note) = note {
        py.import("sys")?.getattr("stderr")?.call_method1("write", (format!("{note}\n"),))?;
    }
    Ok(())
}

/// Diffusion modal coupling: train, sample, evaluate and inspect dmc models from Python.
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
    m.add_function(wrap_pyfunction!(train, m)?)?;
    Ok(())
}
