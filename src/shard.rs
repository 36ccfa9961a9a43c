//! Which shard of the global index space a run produces: `--shard I/N` given by hand, or
//! `--shard auto`, read from the environment a scheduler gives each task of a job:
//!
//! - Slurm job arrays: `SLURM_ARRAY_TASK_ID` with `SLURM_ARRAY_TASK_COUNT` (an array such as
//!   `--array=1-4` or `--array=0-15:4` counts from `SLURM_ARRAY_TASK_MIN` in steps of
//!   `SLURM_ARRAY_TASK_STEP`; a list with holes, `--array=1,3,7`, is refused);
//! - Kubernetes Indexed Jobs: `JOB_COMPLETION_INDEX`, with the count from `--shard-count` or
//!   `DMC_SHARD_COUNT` (Kubernetes does not tell a pod how many completions its Job has);
//! - anything else: `DMC_SHARD=I/N`.
//!
//! An explicit count (`--shard-count` / `DMC_SHARD_COUNT`) also lets single tasks of a Slurm
//! array be resubmitted (`sbatch --array=2 job.sh` sees a count of 1): with it the task id is
//! the shard index as is, so such an array must be numbered from 0. Every source that is set
//! must agree; none set, or a disagreement, is a usage error naming the variables.

use crate::error::{Error, Result};

/// The environment variables `--shard auto` reads, for messages and documentation.
pub const AUTO_VARIABLES: &str = "SLURM_ARRAY_TASK_ID (sbatch --array), JOB_COMPLETION_INDEX \
     (a Kubernetes Indexed Job, with --shard-count or DMC_SHARD_COUNT) or DMC_SHARD=I/N";

/// Parse `I/N` with `0 <= I < N`; `what` names the flag or variable in the error.
pub fn parse(what: &str, s: &str) -> Result<(usize, usize)> {
    let bad = || Error::invalid(format!("{what} `{s}`: expected I/N with 0 <= I < N"));
    let (i, n) = s.split_once('/').ok_or_else(bad)?;
    let (i, n) = (i.trim().parse().map_err(|_| bad())?, n.trim().parse().map_err(|_| bad())?);
    if n == 0 || i >= n {
        return Err(bad());
    }
    Ok((i, n))
}

/// `--shard auto`: the shard `(I, N)` from the scheduler's variables, which `env` looks up
/// (`std::env::var` in the binary, a map in tests), and the variable it came from (for logs).
/// `count` is `--shard-count`, if given.
pub fn from_env(
    env: &dyn Fn(&str) -> Option<String>,
    count: Option<usize>,
) -> Result<((usize, usize), String)> {
    let var = |name: &str| env(name).map(|v| v.trim().to_string()).filter(|v| !v.is_empty());
    let number = |name: &str| -> Result<Option<u64>> {
        var(name)
            .map(|v| {
                v.parse::<u64>()
                    .map_err(|_| Error::invalid(format!("--shard auto: {name}=`{v}` is not a whole number")))
            })
            .transpose()
    };
    let count = explicit_count(count, number("DMC_SHARD_COUNT")?)?;
    let mut found: Vec<(String, (usize, usize))> = Vec::new();
    if let Some(v) = var("DMC_SHARD") {
        found.push((format!("DMC_SHARD={v}"), parse("DMC_SHARD", &v)?));
    }
    if let Some(id) = number("SLURM_ARRAY_TASK_ID")? {
        found.push(slurm(id, count, &number)?);
    }
    if let Some(i) = number("JOB_COMPLETION_INDEX")? {
        let Some(n) = count else {
            return Err(Error::invalid(format!(
                "--shard auto: JOB_COMPLETION_INDEX={i} (a Kubernetes Indexed Job) needs the number of \
                 completions: give --shard-count N or set DMC_SHARD_COUNT"
            )));
        };
        found.push((format!("JOB_COMPLETION_INDEX={i} of {n}"), in_range("JOB_COMPLETION_INDEX", i, n)?));
    }
    let Some((first, shard)) = found.first().cloned() else {
        return Err(Error::invalid(format!(
            "--shard auto: no scheduler task index is set; set {AUTO_VARIABLES}"
        )));
    };
    if let Some((other, s)) = found.iter().find(|(_, s)| *s != shard) {
        return Err(Error::invalid(format!(
            "--shard auto: the scheduler variables disagree: {first} is shard {}/{}, {other} is shard {}/{}",
            shard.0, shard.1, s.0, s.1
        )));
    }
    if let Some(n) = count.filter(|&n| n != shard.1) {
        return Err(Error::invalid(format!(
            "--shard auto: {first} is shard {}/{}, but --shard-count / DMC_SHARD_COUNT says {n} shards",
            shard.0, shard.1
        )));
    }
    Ok((shard, first))
}

/// `--shard-count` and `DMC_SHARD_COUNT`, which must agree when both are given.
fn explicit_count(flag: Option<usize>, var: Option<u64>) -> Result<Option<usize>> {
    let var = var.map(|v| usize::try_from(v).unwrap_or(usize::MAX));
    match (flag, var) {
        (Some(0), _) | (None, Some(0)) => {
            Err(Error::invalid("--shard auto: the shard count must be at least 1"))
        }
        (Some(f), Some(v)) if f != v => {
            Err(Error::invalid(format!("--shard auto: --shard-count {f} and DMC_SHARD_COUNT={v} disagree")))
        }
        (f, v) => Ok(f.or(v)),
    }
}

/// A lone Slurm array task whose id is past the first (`sbatch --array=3 job.sh`, the usual way
/// to resubmit one failed task) with no explicit count and no `DMC_SHARD`: Slurm tells it that
/// its array has one task, so [`from_env`] makes it shard 0/1, which is almost never what the
/// user meant. Returns the task id; the caller adopts the shard of the resumable state beside
/// the output, or refuses ([`lone_task_error`]).
pub fn lone_slurm_task(env: &dyn Fn(&str) -> Option<String>, count: Option<usize>) -> Option<u64> {
    let number = |name: &str| env(name).and_then(|v| v.trim().parse::<u64>().ok());
    let set = |name: &str| env(name).is_some_and(|v| !v.trim().is_empty());
    if count.is_some() || set("DMC_SHARD_COUNT") || set("DMC_SHARD") {
        return None;
    }
    let id = number("SLURM_ARRAY_TASK_ID").filter(|&id| id > 0)?;
    let lone = match number("SLURM_ARRAY_TASK_COUNT") {
        Some(n) => n == 1,
        None => number("SLURM_ARRAY_TASK_MIN") == Some(id) && number("SLURM_ARRAY_TASK_MAX") == Some(id),
    };
    lone.then_some(id)
}

/// The refusal for a [`lone_slurm_task`] with no resumable state to say which shard it is.
pub fn lone_task_error(id: u64) -> Error {
    Error::invalid(format!(
        "--shard auto: SLURM_ARRAY_TASK_ID={id} is the only task of its array (a resubmitted task?), \
         so its shard is ambiguous and no resumable state beside the output says which it is: give \
         the original array's task count with --shard-count N or DMC_SHARD_COUNT (tasks numbered \
         from 0), or --shard I/N"
    ))
}

/// A Slurm array task's shard: its id relative to the array's first id and step, out of the
/// array's task count; with an explicit count, the id itself.
fn slurm(
    id: u64,
    count: Option<usize>,
    number: &dyn Fn(&str) -> Result<Option<u64>>,
) -> Result<(String, (usize, usize))> {
    let tasks = number("SLURM_ARRAY_TASK_COUNT")?;
    if let Some(n) = count {
        if let Some(t) = tasks.filter(|&t| t > n as u64) {
            return Err(Error::invalid(format!(
                "--shard auto: the Slurm array has {t} tasks (SLURM_ARRAY_TASK_COUNT) but --shard-count / \
                 DMC_SHARD_COUNT says {n} shards"
            )));
        }
        let shard = in_range("SLURM_ARRAY_TASK_ID (numbered from 0 with an explicit count)", id, n)?;
        return Ok((format!("SLURM_ARRAY_TASK_ID={id} of {n}"), shard));
    }
    let (min, max) = (number("SLURM_ARRAY_TASK_MIN")?, number("SLURM_ARRAY_TASK_MAX")?);
    let step = number("SLURM_ARRAY_TASK_STEP")?.unwrap_or(1).max(1);
    let base = min.unwrap_or(0);
    let span = max.map(|m| m.checked_sub(base).map(|d| d / step + 1));
    let n = match (tasks, span) {
        (_, Some(None)) => {
            return Err(Error::invalid(format!(
                "--shard auto: SLURM_ARRAY_TASK_MAX={} is below SLURM_ARRAY_TASK_MIN={base}",
                max.unwrap_or(0)
            )))
        }
        (Some(t), Some(Some(s))) if t != s => {
            return Err(Error::invalid(format!(
                "--shard auto: the Slurm array is not one range: SLURM_ARRAY_TASK_COUNT={t}, but ids \
                 {base}..={} in steps of {step} make {s}; submit --array=0-{} (or give --shard-count and \
                 number the tasks from 0)",
                max.unwrap_or(0),
                t.saturating_sub(1)
            )))
        }
        (Some(t), _) => t,
        (None, Some(Some(s))) => s,
        (None, None) => {
            return Err(Error::invalid(format!(
                "--shard auto: SLURM_ARRAY_TASK_ID={id} without SLURM_ARRAY_TASK_COUNT or \
                 SLURM_ARRAY_TASK_MAX: give --shard-count N"
            )))
        }
    };
    let offset = id.checked_sub(base).filter(|o| o % step == 0).ok_or_else(|| {
        Error::invalid(format!(
            "--shard auto: SLURM_ARRAY_TASK_ID={id} is not in the array {base}.. in steps of {step}"
        ))
    })?;
    let n = usize::try_from(n).unwrap_or(usize::MAX);
    let shard = in_range("SLURM_ARRAY_TASK_ID", offset / step, n)?;
    Ok((format!("SLURM_ARRAY_TASK_ID={id} of {n}"), shard))
}

fn in_range(what: &str, i: u64, n: usize) -> Result<(usize, usize)> {
    match usize::try_from(i) {
        Ok(i) if i < n => Ok((i, n)),
        _ => Err(Error::invalid(format!("--shard auto: {what} = {i} is not below the shard count {n}"))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    fn auto(vars: &[(&str, &str)], count: Option<usize>) -> Result<(usize, usize)> {
        let map: BTreeMap<String, String> =
            vars.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect();
        from_env(&|k| map.get(k).cloned(), count).map(|(shard, _)| shard)
    }

    fn err(vars: &[(&str, &str)], count: Option<usize>, needles: &[&str]) {
        let e = auto(vars, count).unwrap_err();
        assert!(matches!(e, Error::Invalid(_)), "{e}");
        let msg = e.to_string();
        assert!(!msg.contains('\n'), "{msg}");
        for n in needles {
            assert!(msg.contains(n), "{msg:?} does not name {n:?}");
        }
    }

    const ARRAY_0_3: [(&str, &str); 4] = [
        ("SLURM_ARRAY_TASK_ID", "2"),
        ("SLURM_ARRAY_TASK_COUNT", "4"),
        ("SLURM_ARRAY_TASK_MIN", "0"),
        ("SLURM_ARRAY_TASK_MAX", "3"),
    ];

    #[test]
    fn slurm_arrays() {
        assert_eq!(auto(&ARRAY_0_3, None).unwrap(), (2, 4));
        // only the id and the count (older Slurm, or a hand-made environment)
        assert_eq!(auto(&ARRAY_0_3[..2], None).unwrap(), (2, 4));
        // --array=1-4: task 3 is the third shard
        let one_based = [
            ("SLURM_ARRAY_TASK_ID", "3"),
            ("SLURM_ARRAY_TASK_COUNT", "4"),
            ("SLURM_ARRAY_TASK_MIN", "1"),
            ("SLURM_ARRAY_TASK_MAX", "4"),
        ];
        assert_eq!(auto(&one_based, None).unwrap(), (2, 4));
        // MIN/MAX without a count
        assert_eq!(auto(&[one_based[0], one_based[2], one_based[3]], None).unwrap(), (2, 4));
        // --array=2-8:3 (what Slurm 22.05 sets: ids 2, 5, 8)
        let stepped = [
            ("SLURM_ARRAY_TASK_ID", "5"),
            ("SLURM_ARRAY_TASK_COUNT", "3"),
            ("SLURM_ARRAY_TASK_MIN", "2"),
            ("SLURM_ARRAY_TASK_MAX", "8"),
            ("SLURM_ARRAY_TASK_STEP", "3"),
        ];
        assert_eq!(auto(&stepped, None).unwrap(), (1, 3));
        let mut off_step = stepped;
        off_step[0].1 = "6";
        err(&off_step, None, &["SLURM_ARRAY_TASK_ID=6", "steps of 3"]);
        // --array=1,3,7 (COUNT 3, MIN 1, MAX 7, STEP 1): not one range
        let holes = [
            ("SLURM_ARRAY_TASK_ID", "3"),
            ("SLURM_ARRAY_TASK_COUNT", "3"),
            ("SLURM_ARRAY_TASK_MIN", "1"),
            ("SLURM_ARRAY_TASK_MAX", "7"),
            ("SLURM_ARRAY_TASK_STEP", "1"),
        ];
        err(&holes, None, &["not one range", "SLURM_ARRAY_TASK_COUNT=3"]);
        err(&[("SLURM_ARRAY_TASK_ID", "2")], None, &["SLURM_ARRAY_TASK_COUNT", "--shard-count"]);
        err(&[("SLURM_ARRAY_TASK_ID", "x")], None, &["SLURM_ARRAY_TASK_ID=`x`"]);
    }

    #[test]
    fn slurm_resubmitted_task_with_an_explicit_count() {
        // `sbatch --array=2 job.sh` after a failure: Slurm says one task, 2..=2
        let resubmitted = [
            ("SLURM_ARRAY_TASK_ID", "2"),
            ("SLURM_ARRAY_TASK_COUNT", "1"),
            ("SLURM_ARRAY_TASK_MIN", "2"),
            ("SLURM_ARRAY_TASK_MAX", "2"),
        ];
        assert_eq!(auto(&resubmitted, None).unwrap(), (0, 1), "without a count it is a 1-task array");
        assert_eq!(auto(&resubmitted, Some(4)).unwrap(), (2, 4));
        let mut env = resubmitted.to_vec();
        env.push(("DMC_SHARD_COUNT", "4"));
        assert_eq!(auto(&env, None).unwrap(), (2, 4));
        err(&env, Some(5), &["--shard-count 5", "DMC_SHARD_COUNT=4"]);
        // an array larger than the stated count, and an id past it
        err(&ARRAY_0_3, Some(2), &["4 tasks", "2 shards"]);
        let mut past = ARRAY_0_3;
        past[0].1 = "3";
        err(&past[..1], Some(3), &["= 3", "shard count 3"]);
    }

    #[test]
    fn a_lone_task_past_the_first_is_told_apart() {
        let lone = |vars: &[(&str, &str)], count: Option<usize>| {
            let map: BTreeMap<String, String> =
                vars.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect();
            lone_slurm_task(&|k| map.get(k).cloned(), count)
        };
        let resubmitted = [
            ("SLURM_ARRAY_TASK_ID", "2"),
            ("SLURM_ARRAY_TASK_COUNT", "1"),
            ("SLURM_ARRAY_TASK_MIN", "2"),
            ("SLURM_ARRAY_TASK_MAX", "2"),
        ];
        assert_eq!(lone(&resubmitted, None), Some(2));
        assert_eq!(lone(&[resubmitted[0], resubmitted[2], resubmitted[3]], None), Some(2), "MIN = MAX = id");
        // an explicit count or shard decides; task 0 of one task and a real array are plain
        assert_eq!(lone(&resubmitted, Some(4)), None);
        let mut env = resubmitted.to_vec();
        env.push(("DMC_SHARD_COUNT", "4"));
        assert_eq!(lone(&env, None), None);
        env[4] = ("DMC_SHARD", "2/4");
        assert_eq!(lone(&env, None), None);
        assert_eq!(lone(&[("SLURM_ARRAY_TASK_ID", "0"), ("SLURM_ARRAY_TASK_COUNT", "1")], None), None);
        assert_eq!(lone(&ARRAY_0_3, None), None);
        let msg = lone_task_error(2).to_string();
        assert!(
            msg.contains("SLURM_ARRAY_TASK_ID=2") && msg.contains("--shard-count") && !msg.contains('\n'),
            "{msg}"
        );
    }

    #[test]
    fn kubernetes_indexed_jobs() {
        assert_eq!(auto(&[("JOB_COMPLETION_INDEX", "7")], Some(8)).unwrap(), (7, 8));
        assert_eq!(auto(&[("JOB_COMPLETION_INDEX", "0"), ("DMC_SHARD_COUNT", "3")], None).unwrap(), (0, 3));
        err(
            &[("JOB_COMPLETION_INDEX", "7")],
            None,
            &["JOB_COMPLETION_INDEX=7", "--shard-count", "DMC_SHARD_COUNT"],
        );
        err(&[("JOB_COMPLETION_INDEX", "8")], Some(8), &["JOB_COMPLETION_INDEX", "= 8", "shard count 8"]);
        err(&[("JOB_COMPLETION_INDEX", "1")], Some(0), &["at least 1"]);
    }

    #[test]
    fn plain_variable_agreement_and_nothing_set() {
        assert_eq!(auto(&[("DMC_SHARD", "1/3")], None).unwrap(), (1, 3));
        assert_eq!(auto(&[("DMC_SHARD", " 1/3 ")], Some(3)).unwrap(), (1, 3));
        err(&[("DMC_SHARD", "3/3")], None, &["DMC_SHARD `3/3`", "0 <= I < N"]);
        err(&[("DMC_SHARD", "1/3")], Some(4), &["DMC_SHARD=1/3", "says 4 shards"]);
        // every source set agrees: fine; one disagrees: named
        let mut both = ARRAY_0_3.to_vec();
        both.push(("DMC_SHARD", "2/4"));
        assert_eq!(auto(&both, None).unwrap(), (2, 4));
        both.push(("JOB_COMPLETION_INDEX", "1"));
        err(&both, Some(4), &["disagree", "DMC_SHARD=2/4", "JOB_COMPLETION_INDEX=1"]);
        // nothing (empty values count as unset)
        err(
            &[],
            None,
            &["no scheduler task index", "SLURM_ARRAY_TASK_ID", "JOB_COMPLETION_INDEX", "DMC_SHARD"],
        );
        err(&[("SLURM_ARRAY_TASK_ID", ""), ("DMC_SHARD", "")], Some(2), &["no scheduler task index"]);
    }

    #[test]
    fn the_source_is_named() {
        let map = BTreeMap::from([("JOB_COMPLETION_INDEX".to_string(), "1".to_string())]);
        let (_, source) = from_env(&|k| map.get(k).cloned(), Some(2)).unwrap();
        assert_eq!(source, "JOB_COMPLETION_INDEX=1 of 2");
    }

    #[test]
    fn by_hand() {
        assert_eq!(parse("--shard", "0/1").unwrap(), (0, 1));
        for bad in ["1/1", "a/2", "2", "-1/2", "0/0"] {
            let e = parse("--shard", bad).unwrap_err().to_string();
            assert!(e.contains(&format!("--shard `{bad}`")), "{e}");
        }
    }
}
