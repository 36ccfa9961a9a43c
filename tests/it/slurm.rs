//! A real single-node Slurm cluster (Debian's `slurm-wlm` and `munge`): the test starts
//! `munged`, `slurmctld` and `slurmd` itself with a generated `slurm.conf` in a temporary
//! directory, submits `scripts/slurm-array.sbatch` (the file docs/cluster.md documents) as a
//! 4-task array with `--shard auto`, preempts one task mid-run (`scontrol requeue`: Slurm's
//! SIGTERM), kills another one's process outright (SIGKILL, as when a node is lost) and
//! resubmits it the usual way (`sbatch --array=2`, which Slurm reports as a 1-task array: dmc
//! takes shard 2/4 from the state the killed run left), lets both run again, merges the shards with `dmc merge` and compares the result with one
//! unsharded run: the same file, byte for byte. The daemons are stopped at the end, also when the
//! test fails. Without Slurm installed it skips, saying why (under CI that is a failure).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The request of every task: 8 chunks of 16 trajectories per shard.
const REQUEST: &str = "--mode all -n 128 --steps 100 --batch-size 16 --backend cpu --progress-every 0.5";

fn have(cmd: &str) -> bool {
    let dirs = std::env::var("PATH").unwrap_or_default();
    std::env::split_paths(&format!("{dirs}:/usr/sbin:/sbin")).any(|d| d.join(cmd).is_file())
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// The daemons of the test cluster; dropped, it cancels the job and stops them.
struct Cluster {
    dir: PathBuf,
    conf: PathBuf,
    daemons: Vec<(&'static str, Child)>,
    jobs: Vec<String>,
}

impl Cluster {
    fn start(dir: &Path) -> Cluster {
        let mut c = Cluster {
            dir: dir.to_path_buf(),
            conf: dir.join("slurm.conf"),
            daemons: Vec::new(),
            jobs: Vec::new(),
        };
        for sub in ["munge", "sock", "state", "spool", "log"] {
            std::fs::create_dir_all(dir.join(sub)).unwrap();
        }
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(dir.join("munge"), std::fs::Permissions::from_mode(0o700)).unwrap();
        std::fs::set_permissions(dir.join("sock"), std::fs::Permissions::from_mode(0o755)).unwrap();
        let key = dir.join("munge/munge.key");
        let mut bytes = vec![0u8; 1024];
        use std::io::Read;
        std::fs::File::open("/dev/urandom").unwrap().read_exact(&mut bytes).unwrap();
        std::fs::write(&key, &bytes).unwrap();
        std::fs::set_permissions(&key, std::fs::Permissions::from_mode(0o400)).unwrap();
        let socket = dir.join("sock/munge.socket");
        let p = |s: &str| dir.join(s).display().to_string();
        let munged = Command::new("munged")
            .args(["-F", "--force", &format!("--key-file={}", key.display())])
            .arg(format!("--socket={}", socket.display()))
            .args([format!("--pid-file={}", p("munge/pid")), format!("--log-file={}", p("log/munged.log"))])
            .arg(format!("--seed-file={}", p("munge/seed")))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        c.daemons.push(("munged", munged));
        c.wait_for("the munge socket", || socket.exists());

        let host = std::fs::read_to_string("/proc/sys/kernel/hostname").unwrap();
        let host = host.trim().split('.').next().unwrap();
        let (ctld_port, d_port) = (free_port(), free_port());
        let cpus = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
        let conf = format!(
            "ClusterName=dmctest{pid}\nSlurmctldHost={host}(127.0.0.1)\nSlurmctldPort={ctld_port}\n\
             SlurmdPort={d_port}\nSlurmUser=root\nSlurmdUser=root\nAuthType=auth/munge\nCredType=cred/munge\n\
             AuthInfo=socket={sock}\nProctrackType=proctrack/linuxproc\nTaskPlugin=task/none\n\
             SelectType=select/cons_tres\nSelectTypeParameters=CR_CPU\nSchedulerType=sched/builtin\n\
             MpiDefault=none\nReturnToService=2\nJobRequeue=1\nStateSaveLocation={state}\n\
             SlurmdSpoolDir={spool}\nSlurmctldPidFile={ctld_pid}\nSlurmdPidFile={d_pid}\n\
             SlurmctldLogFile={ctld_log}\nSlurmdLogFile={d_log}\n\
             NodeName={host} NodeAddr=127.0.0.1 CPUs={cpus} RealMemory=1000 State=UNKNOWN\n\
             PartitionName=test Nodes={host} Default=YES MaxTime=INFINITE State=UP\n",
            pid = std::process::id(),
            sock = socket.display(),
            state = p("state"),
            spool = p("spool"),
            ctld_pid = p("slurmctld.pid"),
            d_pid = p("slurmd.pid"),
            ctld_log = p("log/slurmctld.log"),
            d_log = p("log/slurmd.log"),
        );
        std::fs::write(&c.conf, conf).unwrap();
        for (name, args) in [("slurmctld", vec!["-D", "-i"]), ("slurmd", vec!["-D"])] {
            let child = Command::new(name)
                .args(&args)
                .args(["-f", &c.conf.display().to_string()])
                .env("SLURM_CONF", &c.conf)
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .spawn()
                .unwrap();
            c.daemons.push((name, child));
        }
        c.wait_for("the node to be idle", || c.slurm("sinfo", &["-h", "-o", "%t"]).trim() == "idle");
        c
    }

    /// Run a Slurm client command against this cluster; its stdout.
    fn slurm(&self, cmd: &str, args: &[&str]) -> String {
        let o = Command::new(cmd)
            .args(args)
            .env("SLURM_CONF", &self.conf)
            .current_dir(&self.dir)
            .output()
            .unwrap();
        String::from_utf8_lossy(&o.stdout).into_owned()
    }

    /// `JobState` of array task `id` (`JOB_I`).
    fn state(&self, id: &str) -> String {
        let out = self.slurm("scontrol", &["-o", "show", "job", id]);
        out.split_whitespace().find_map(|f| f.strip_prefix("JobState=")).unwrap_or("?").to_string()
    }

    fn wait_for(&self, what: &str, mut done: impl FnMut() -> bool) {
        let t0 = Instant::now();
        while !done() {
            assert!(t0.elapsed() < Duration::from_secs(120), "waited 120 s for {what}\n{}", self.logs());
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// The daemons' and the tasks' logs, for a failure message.
    fn logs(&self) -> String {
        let mut s = String::new();
        let mut files: Vec<PathBuf> = ["log/slurmctld.log", "log/slurmd.log", "log/munged.log"]
            .iter()
            .map(|f| self.dir.join(f))
            .collect();
        files.extend(
            std::fs::read_dir(&self.dir)
                .unwrap()
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|e| e == "log")),
        );
        for f in files {
            let text = std::fs::read_to_string(&f).unwrap_or_default();
            let tail: Vec<&str> = text.lines().rev().take(15).collect();
            s += &format!("--- {}\n{}\n", f.display(), tail.into_iter().rev().collect::<Vec<_>>().join("\n"));
        }
        s
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        for job in &self.jobs {
            self.slurm("scancel", &[job]);
        }
        for (_, child) in self.daemons.iter_mut().rev() {
            let _ = Command::new("kill").arg(child.id().to_string()).status();
            let t0 = Instant::now();
            while child.try_wait().ok().flatten().is_none() && t0.elapsed() < Duration::from_secs(10) {
                std::thread::sleep(Duration::from_millis(20));
            }
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

/// Chunks the journal of a shard vouches for.
fn journaled(shard: &Path) -> usize {
    let name = format!(".{}.journal", shard.file_name().unwrap().to_string_lossy());
    let text = std::fs::read_to_string(shard.with_file_name(name)).unwrap_or_default();
    text.lines().count().saturating_sub(1)
}

/// The pid of the dmc process writing `shard` (found by its command line).
fn writer_pid(shard: &Path) -> Option<u32> {
    let want = shard.display().to_string();
    std::fs::read_dir("/proc").ok()?.filter_map(|e| e.ok()).find_map(|e| {
        let pid: u32 = e.file_name().to_str()?.parse().ok()?;
        let cmd = std::fs::read(e.path().join("cmdline")).ok()?;
        let args: Vec<String> =
            cmd.split(|&b| b == 0).map(|a| String::from_utf8_lossy(a).into_owned()).collect();
        (args.first()?.ends_with("dmc") && args.contains(&want)).then_some(pid)
    })
}

#[test]
fn a_slurm_array_with_a_preempted_and_a_killed_task_merges_to_the_unsharded_run() {
    let missing: Vec<&str> =
        ["munged", "slurmctld", "slurmd", "sbatch", "scontrol"].into_iter().filter(|c| !have(c)).collect();
    if !missing.is_empty() {
        dmc::testing::skip(&format!(
            "Slurm is not installed ({} missing: apt-get install slurm-wlm munge)",
            missing.join(", ")
        ));
        return;
    }
    if !is_root() {
        dmc::testing::skip("the test cluster runs its daemons as root (SlurmUser=root); not root here");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    let dmc = env!("CARGO_BIN_EXE_dmc");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/slurm-array.sbatch");
    let t0 = Instant::now();
    let mut cluster = Cluster::start(p);
    eprintln!("[{:?}] up", t0.elapsed());

    // the reference: one unsharded run of the same request
    let o = Command::new(dmc)
        .arg("sample")
        .args(REQUEST.split(' '))
        .args(["-q", "-o", "full.safetensors"])
        .current_dir(p)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    eprintln!("[{:?}] reference", t0.elapsed());
    let shards = p.join("shards");
    let submit = |cluster: &mut Cluster, extra: &[&str]| {
        let out = Command::new("sbatch")
            .args(["--parsable", "--cpus-per-task=1"])
            .args(extra)
            .arg(&script)
            .env("SLURM_CONF", &cluster.conf)
            .env("DMC", dmc)
            .env("DMC_OUT", &shards)
            .env("DMC_ARGS", REQUEST)
            .current_dir(p)
            .output()
            .unwrap();
        assert!(out.status.success(), "sbatch: {}\n{}", String::from_utf8_lossy(&out.stderr), cluster.logs());
        let job = String::from_utf8(out.stdout).unwrap().trim().to_string();
        cluster.jobs.push(job.clone());
        job
    };
    let job = submit(&mut cluster, &[]);
    let mut resubmitted = None;
    let mut requeued = None;
    let shard = |i: usize| shards.join(format!("shard-{i}.safetensors"));
    let task = |i: usize| format!("{job}_{i}");

    // task 1: preempted mid-run (requeue: Slurm sends SIGTERM), task 2: its process killed
    for (i, how) in [(1, "requeue"), (2, "SIGKILL")] {
        cluster.wait_for(&format!("task {i} to finish a chunk"), || journaled(&shard(i)) >= 1);
        assert!(!shard(i).exists(), "task {i} finished before it could be interrupted");
        if how == "requeue" {
            cluster.slurm("scontrol", &["requeue", &task(i)]);
        } else {
            let pid = writer_pid(&shard(i)).expect("the dmc process of task 2");
            assert!(Command::new("kill").args(["-KILL", &pid.to_string()]).status().unwrap().success());
            cluster.wait_for(&format!("task {i} to fail"), || cluster.state(&task(i)) == "FAILED");
            // resubmitted the way Slurm users do it: a new 1-task array of the dead task, which
            // Slurm describes as task 2 of a 1-task array; it must resume shard 2/4 from the
            // state the killed run left, not compute another shard
            let again = submit(&mut cluster, &[&format!("--array={i}")]);
            resubmitted = Some(format!("{again}_{i}"));
        }
        eprintln!("[{:?}] {i} {how}", t0.elapsed());
        if how == "requeue" {
            cluster.wait_for(&format!("task {i} to be requeued"), || cluster.state(&task(i)) == "PENDING");
            requeued = Some((Instant::now(), task(i)));
        }
    }
    // a requeued job waits (BeginTime); let it start again now, but not within two seconds of
    // the requeue: slurmd keeps the requeued run's credential revoked and compares times in
    // whole seconds, so a relaunch allocated within the requeue's second is refused ("Job
    // credential revoked") and the task ends FAILED instead of running again (Slurm's own
    // delay before a requeued job starts is what normally keeps clear of that)
    let (at, requeued) = requeued.unwrap();
    std::thread::sleep(Duration::from_secs(2).saturating_sub(at.elapsed()));
    cluster.slurm("scontrol", &["update", &format!("JobId={requeued}"), "StartTime=now"]);
    let again = resubmitted.unwrap();
    let done = [task(0), task(1), again.clone(), task(3)];
    cluster.wait_for("every task to complete", || done.iter().all(|t| cluster.state(t) == "COMPLETED"));
    eprintln!("[{:?}] all done", t0.elapsed());
    for (i, run, signal_line) in [(1, &done[1], true), (2, &done[2], false)] {
        let log = std::fs::read_to_string(p.join(format!("dmc-{run}.log"))).unwrap();
        assert!(log.contains("resuming after trajectory"), "task {i} did not resume:\n{log}");
        assert_eq!(log.contains("interrupted by signal 15"), signal_line, "task {i}:\n{log}");
        assert!(log.contains("progress: "), "task {i} logged no progress:\n{log}");
    }
    let log = std::fs::read_to_string(p.join(format!("dmc-{}.log", done[2]))).unwrap();
    assert!(
        log.contains("SLURM_ARRAY_TASK_ID=2 is the only task of its array; resuming shard 2/4"),
        "the resubmitted task did not take its shard from the resumable state:\n{log}"
    );

    let o = Command::new(dmc)
        .args(["merge", "-o", "merged.safetensors"])
        .arg(&shards)
        .current_dir(p)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (merged, full) = (
        std::fs::read(p.join("merged.safetensors")).unwrap(),
        std::fs::read(p.join("full.safetensors")).unwrap(),
    );
    assert!(merged == full, "the merged shards differ from the unsharded run");
    drop(cluster);
}

/// Effective uid 0.
fn is_root() -> bool {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines().find(|l| l.starts_with("Uid:")).map(|l| l.split_whitespace().nth(2) == Some("0"))
        })
        .unwrap_or(false)
}
