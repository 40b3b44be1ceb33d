//! The chaos run's processes: a coordinator and search workers of the `drfsearch` binary on
//! loopback, each with its own log file in the run's folder, and the signals dealt to them.

use std::net::{Ipv4Addr, SocketAddr, TcpListener};
use std::path::PathBuf;
use std::process::Stdio;
use std::time::{Duration, Instant};

use nix::sys::signal::Signal;
use nix::unistd::Pid;
use tokio::process::{Child, Command};

use super::{ChaosConfig, Error, metrics_port};

/// The coordinator and worker processes, and how to start them again.
pub(super) struct Cluster {
    exe: PathBuf,
    dir: PathBuf,
    db: PathBuf,
    data: PathBuf,
    port: u16,
    /// The coordinator's Prometheus port.
    metrics_port: u16,
    /// `drfsearch_stale_reports_total` as last scraped, per coordinator process.
    stale: Vec<u64>,
    pub(super) url: String,
    lease_s: f64,
    max_attempts: u32,
    shard_size: u64,
    checkpoint: Option<PathBuf>,
    worker_args: Vec<String>,
    coordinator: Option<Child>,
    coordinator_gen: u32,
    workers: Vec<Option<Child>>,
    /// Frozen workers and when to let each go on.
    frozen: Vec<(usize, Instant)>,
    /// Worker processes started so far (names and log files).
    spawned: u32,
}

impl Cluster {
    pub(super) fn new(cfg: &ChaosConfig, db: PathBuf) -> Result<Cluster, Error> {
        let port = free_port()?;
        Ok(Cluster {
            exe: cfg.exe.clone(),
            dir: cfg.dir.clone(),
            db,
            data: cfg.dataset_root.clone(),
            port,
            metrics_port: metrics_port(port)?,
            stale: Vec::new(),
            url: format!("http://127.0.0.1:{port}"),
            lease_s: cfg.lease.as_secs_f64(),
            max_attempts: cfg.max_attempts,
            shard_size: cfg.shard_size,
            checkpoint: cfg.register_checkpoint.clone(),
            worker_args: cfg.worker_args.clone(),
            coordinator: None,
            coordinator_gen: 0,
            workers: Vec::new(),
            frozen: Vec::new(),
            spawned: 0,
        })
    }

    pub(super) fn workers(&self) -> usize {
        self.workers.len()
    }

    pub(super) fn is_frozen(&self, i: usize) -> bool {
        self.frozen.iter().any(|(w, _)| *w == i)
    }

    /// Stale reports ignored, summed over the coordinator processes.
    pub(super) fn stale(&self) -> u64 {
        self.stale.iter().sum()
    }

    /// Starts `cmd` with its stdout and stderr in `<name>.log` of the run's folder, killed
    /// when dropped.
    fn spawn(&self, cmd: &mut Command, name: &str, what: &str) -> Result<Child, Error> {
        let path = self.dir.join(format!("{name}.log"));
        let f = std::fs::File::create(&path)
            .map_err(Error::io(format!("creating {}", path.display())))?;
        let out = f
            .try_clone()
            .map_err(Error::io(format!("opening {}", path.display())))?;
        cmd.env("DRFSEARCH_LOG", "info")
            .stdin(Stdio::null())
            .stdout(out)
            .stderr(f)
            .kill_on_drop(true)
            .spawn()
            .map_err(Error::io(format!("starting {what}")))
    }

    /// Starts a coordinator process and waits until it answers a health check.
    pub(super) async fn start_coordinator(&mut self) -> Result<(), Error> {
        self.coordinator_gen += 1;
        let log = format!("coordinator-{}", self.coordinator_gen);
        let mut cmd = Command::new(&self.exe);
        cmd.arg("coordinator");
        if let Some(ck) = &self.checkpoint {
            cmd.arg("--register-checkpoint").arg(ck);
        }
        cmd.args(["--listen", &format!("127.0.0.1:{}", self.port)])
            .arg("--db")
            .arg(&self.db)
            .arg("--dataset-root")
            .arg(&self.data)
            .args(["--lease-s", &self.lease_s.to_string()])
            .args(["--shard-size", &self.shard_size.to_string()])
            .args(["--max-attempts", &self.max_attempts.to_string()])
            .args(["--reaper-ms", "200", "--idle-poll-ms", "50"])
            .args([
                "--metrics-listen",
                &format!("127.0.0.1:{}", self.metrics_port),
            ]);
        self.coordinator = Some(self.spawn(&mut cmd, &log, "the coordinator process")?);
        self.stale.push(0);
        let give_up = Instant::now() + Duration::from_secs(60);
        loop {
            let up = drfsearch_proto::health::check(&self.url, "", Duration::from_secs(2)).await;
            if up.is_ok() {
                return Ok(());
            }
            if let Some(c) = self.coordinator.as_mut()
                && let Some(exit) = c
                    .try_wait()
                    .map_err(Error::io("waiting for the coordinator"))?
            {
                return Err(Error::Process(format!(
                    "the coordinator exited ({exit}); see {}",
                    self.dir.join(format!("{log}.log")).display()
                )));
            }
            if Instant::now() >= give_up {
                return Err(Error::Process(
                    "the coordinator did not serve within 60 s".into(),
                ));
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }

    /// Reads the running coordinator's `drfsearch_stale_reports_total` (summed over its
    /// labels) into this process's entry; nothing when it does not answer.
    pub(super) async fn scrape_stale(&mut self) {
        if let Some(n) = scrape_counter(self.metrics_port, "drfsearch_stale_reports_total").await
            && let Some(last) = self.stale.last_mut()
        {
            *last = n;
        }
    }

    pub(super) async fn kill_coordinator(&mut self) -> Result<(), Error> {
        self.scrape_stale().await;
        if let Some(mut c) = self.coordinator.take() {
            c.kill()
                .await
                .map_err(Error::io("killing the coordinator"))?;
        }
        Ok(())
    }

    /// Starts worker `i` (a new process with a new name, its own policy cache).
    pub(super) fn start_worker(&mut self, i: usize) -> Result<(), Error> {
        self.spawned += 1;
        let name = format!("worker-{i}-{}", self.spawned);
        let mut cmd = Command::new(&self.exe);
        cmd.arg("worker")
            .args(["--coordinator", &self.url, "--name", &name])
            .arg("--policy-cache")
            .arg(self.dir.join(format!("policy-cache-{i}")))
            .args(&self.worker_args);
        let child = self.spawn(&mut cmd, &name, "a worker process")?;
        if self.workers.len() <= i {
            self.workers.resize_with(i + 1, || None);
        }
        self.workers[i] = Some(child);
        Ok(())
    }

    /// SIGSTOP to worker `i`; [`Self::thaw_due`] sends SIGCONT after `for_`.
    pub(super) fn freeze_worker(&mut self, i: usize, for_: Duration) -> Result<(), Error> {
        if let Some(pid) = self.workers.get(i).and_then(|w| w.as_ref()?.id()) {
            signal(pid, Signal::SIGSTOP)?;
            self.frozen.push((i, Instant::now() + for_));
        }
        Ok(())
    }

    /// SIGCONT to every frozen worker whose time is up.
    pub(super) fn thaw_due(&mut self) -> Result<(), Error> {
        let now = Instant::now();
        let (due, later): (Vec<_>, Vec<_>) = self.frozen.drain(..).partition(|(_, t)| *t <= now);
        self.frozen = later;
        for (i, _) in due {
            if let Some(pid) = self.workers.get(i).and_then(|w| w.as_ref()?.id()) {
                signal(pid, Signal::SIGCONT)?;
            }
        }
        Ok(())
    }

    /// SIGTERM to every worker in turn (a frozen one is let go on first, or it could not
    /// drain), waiting for each to exit before a new process takes its place. Returns how many
    /// were drained.
    pub(super) async fn rolling_drain(&mut self) -> Result<u32, Error> {
        let mut drained = 0;
        for i in 0..self.workers.len() {
            if self.is_frozen(i) {
                self.frozen.retain(|(w, _)| *w != i);
                if let Some(pid) = self.workers[i].as_ref().and_then(Child::id) {
                    signal(pid, Signal::SIGCONT)?;
                }
            }
            if let Some(mut w) = self.workers[i].take() {
                if let Some(pid) = w.id() {
                    signal(pid, Signal::SIGTERM)?;
                }
                let give_up = Instant::now() + Duration::from_secs(120);
                loop {
                    self.thaw_due()?;
                    self.scrape_stale().await;
                    if w.try_wait()
                        .map_err(Error::io("waiting for a worker"))?
                        .is_some()
                    {
                        break;
                    }
                    if Instant::now() >= give_up {
                        return Err(Error::Process(format!(
                            "worker {i} did not drain within 120 s of SIGTERM"
                        )));
                    }
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
                drained += 1;
            }
            self.start_worker(i)?;
        }
        Ok(drained)
    }

    /// SIGTERM to the coordinator, and waits for it to drain and exit.
    pub(super) async fn stop_coordinator(&mut self) -> Result<(), Error> {
        self.scrape_stale().await;
        if let Some(mut c) = self.coordinator.take() {
            if let Some(pid) = c.id() {
                signal(pid, Signal::SIGTERM)?;
            }
            // Frozen workers are let go on at their time meanwhile: the wait is part of the run.
            let give_up = Instant::now() + Duration::from_secs(30);
            loop {
                self.thaw_due()?;
                if c.try_wait()
                    .map_err(Error::io("waiting for the coordinator"))?
                    .is_some()
                {
                    break;
                }
                if Instant::now() >= give_up {
                    return Err(Error::Process(
                        "the coordinator did not stop within 30 s of SIGTERM".into(),
                    ));
                }
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
        }
        Ok(())
    }

    pub(super) async fn kill_worker(&mut self, i: usize) -> Result<(), Error> {
        self.frozen.retain(|(w, _)| *w != i);
        if let Some(mut w) = self.workers.get_mut(i).and_then(Option::take) {
            w.kill().await.map_err(Error::io("killing a worker"))?;
        }
        Ok(())
    }

    /// Kills every process and waits for each.
    pub(super) async fn stop(&mut self) {
        for mut w in self.workers.iter_mut().filter_map(Option::take) {
            let _ = w.kill().await;
        }
        let _ = self.kill_coordinator().await;
    }
}

fn signal(pid: u32, sig: Signal) -> Result<(), Error> {
    let raw = i32::try_from(pid).map_err(|_| Error::Process(format!("process id {pid}")))?;
    nix::sys::signal::kill(Pid::from_raw(raw), sig).map_err(|e| Error::Io {
        what: format!("sending {sig} to process {pid}"),
        source: e.into(),
    })
}

/// A port on loopback that was free a moment ago (the coordinator is restarted on it).
pub(super) fn free_port() -> Result<u16, Error> {
    let l = TcpListener::bind(SocketAddr::from((Ipv4Addr::LOCALHOST, 0)))
        .map_err(Error::io("finding a free port on 127.0.0.1"))?;
    Ok(l.local_addr()
        .map_err(Error::io("finding a free port on 127.0.0.1"))?
        .port())
}

/// Sums the samples of `counter` (all its label sets) on the Prometheus endpoint at
/// `127.0.0.1:port`; None when it does not answer.
async fn scrape_counter(port: u16, counter: &str) -> Option<u64> {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let read = async {
        let mut s = tokio::net::TcpStream::connect((Ipv4Addr::LOCALHOST, port)).await?;
        s.write_all(b"GET /metrics HTTP/1.0\r\nHost: 127.0.0.1\r\n\r\n")
            .await?;
        let mut body = String::new();
        s.read_to_string(&mut body).await?;
        std::io::Result::Ok(body)
    };
    let body = tokio::time::timeout(Duration::from_secs(2), read)
        .await
        .ok()?
        .ok()?;
    let sum = body
        .lines()
        .filter(|l| l.starts_with(counter) && !l.starts_with('#'))
        .filter_map(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
        .sum::<f64>();
    Some(sum as u64)
}
