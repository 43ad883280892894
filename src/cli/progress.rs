//! How a job's progress reaches a person or a log: a bar on a terminal (indicatif), plain lines or
//! JSON lines otherwise. `pointd run` feeds it through the jobs' `Progress` trait, `pointd client
//! job --wait` from the long-polled job record.

use std::io::{IsTerminal, Read, Seek, SeekFrom, Write};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use serde_json::json;

use crate::algo::Progress;

/// How progress is shown on stderr.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ProgressMode {
    /// A bar when stderr is a terminal, plain lines otherwise.
    Auto,
    /// A bar (stage, fraction, elapsed time, ETA), even when stderr is not a terminal.
    Bar,
    /// One line per stage change, and at most every 5 s within a stage.
    Plain,
    /// The plain lines as JSON: {"stage","fraction","elapsedMs"}.
    Json,
    /// Nothing.
    None,
}

/// The output flags `pointd run` and `pointd client` share.
#[derive(clap::Args, Debug, Clone)]
pub struct OutputArgs {
    /// Progress on stderr: auto (a bar on a terminal, plain lines in a log), bar, plain, json
    /// (one {"stage","fraction","elapsedMs"} object per line) or none.
    #[arg(long, value_enum, default_value_t = ProgressMode::Auto, global = true)]
    pub progress: ProgressMode,
    /// Print nothing on stderr but errors (results still go to stdout).
    #[arg(long, short, global = true)]
    pub quiet: bool,
}

impl ProgressMode {
    /// `auto` decided by looking at stderr.
    fn resolve(self) -> ProgressMode {
        if self != ProgressMode::Auto {
            return self;
        }
        let dumb = std::env::var("TERM").is_ok_and(|t| t == "dumb");
        if std::io::stderr().is_terminal() && !dumb {
            ProgressMode::Bar
        } else {
            ProgressMode::Plain
        }
    }
}

impl OutputArgs {
    /// The mode in force: `--quiet` wins over `--progress`.
    pub fn mode(&self) -> ProgressMode {
        if self.quiet {
            ProgressMode::None
        } else {
            self.progress
        }
    }
}

/// Within a stage, plain and JSON lines come at most this often.
const LINE_EVERY: Duration = Duration::from_secs(5);

/// Stage changes kept between two renders; a job that flips stages faster loses the middle ones.
const MAX_PENDING: usize = 16;

/// The stage `finish` reports (not `done`, which many jobs report before their output is written).
const DONE: &str = "finished";

/// A stage change as seen by `report`, for the render thread.
struct Change {
    stage: String,
    fraction: f64,
    at: Duration,
}

/// What `report` writes and the render thread reads.
struct Shared {
    enabled: bool,
    start: Instant,
    /// The latest fraction, as f64 bits.
    fraction: AtomicU64,
    /// A hash of the current stage: `report` compares against it without a lock, so the mutex
    /// below is taken only when the stage changes.
    stage_key: AtomicU64,
    changes: Mutex<(String, Vec<Change>)>,
    stop: Mutex<bool>,
    wake: Condvar,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// FNV-1a: a stage name is a few bytes, and this costs less than the comparison a lock would guard.
fn stage_key(stage: &str) -> u64 {
    stage.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
    })
}

impl Progress for Shared {
    fn report(&self, fraction: f64, stage: &str) {
        if !self.enabled {
            return;
        }
        let f = if fraction.is_finite() {
            fraction.clamp(0.0, 1.0)
        } else {
            0.0
        };
        self.fraction.store(f.to_bits(), Ordering::Relaxed);
        let key = stage_key(stage);
        if key == self.stage_key.load(Ordering::Relaxed) {
            return;
        }
        let mut c = lock(&self.changes);
        if c.0 != stage {
            c.0 = stage.to_string();
            if c.1.len() >= MAX_PENDING {
                c.1.remove(0);
            }
            c.1.push(Change {
                stage: stage.to_string(),
                fraction: f,
                at: self.start.elapsed(),
            });
        }
        self.stage_key.store(key, Ordering::Relaxed);
    }

    fn is_canceled(&self) -> bool {
        false
    }
}

/// A cheap, cloneable `Progress` that feeds a [`Reporter`]; `Send + 'static`, so it can travel
/// with an upload body.
#[derive(Clone)]
pub struct ProgressHandle(Arc<Shared>);

impl Progress for ProgressHandle {
    fn report(&self, fraction: f64, stage: &str) {
        self.0.report(fraction, stage)
    }
    fn is_canceled(&self) -> bool {
        false
    }
}

/// Renders progress on stderr from a thread of its own, so `report` (called from rayon threads,
/// often) only stores atomics and, on a stage change, takes one short lock.
pub struct Reporter {
    shared: Arc<Shared>,
    render: Option<JoinHandle<()>>,
}

impl Reporter {
    pub fn new(mode: ProgressMode) -> Reporter {
        let mode = mode.resolve();
        let shared = Arc::new(Shared {
            enabled: mode != ProgressMode::None,
            start: Instant::now(),
            fraction: AtomicU64::new(0),
            stage_key: AtomicU64::new(stage_key("")),
            changes: Mutex::new((String::new(), Vec::new())),
            stop: Mutex::new(false),
            wake: Condvar::new(),
        });
        let render = shared.enabled.then(|| {
            let s = shared.clone();
            std::thread::spawn(move || render(&s, mode))
        });
        Reporter { shared, render }
    }

    pub fn handle(&self) -> ProgressHandle {
        ProgressHandle(self.shared.clone())
    }

    /// Reports the last stage, `finished`, and waits until it is on stderr.
    pub fn finish(mut self) {
        self.shared.report(1.0, DONE);
        self.stop();
    }

    fn stop(&mut self) {
        *lock(&self.shared.stop) = true;
        self.shared.wake.notify_all();
        if let Some(t) = self.render.take() {
            let _ = t.join();
        }
    }
}

impl Progress for Reporter {
    fn report(&self, fraction: f64, stage: &str) {
        self.shared.report(fraction, stage)
    }
    fn is_canceled(&self) -> bool {
        false
    }
}

/// Dropped without `finish` (an error): the bar is cleared before the error is printed.
impl Drop for Reporter {
    fn drop(&mut self) {
        self.stop();
    }
}

/// `1.2s`, `3m07s`, `2h05m`.
pub fn human(d: Duration) -> String {
    let s = d.as_secs();
    if s < 60 {
        format!("{:.1}s", d.as_secs_f64())
    } else if s < 3600 {
        format!("{}m{:02}s", s / 60, s % 60)
    } else {
        format!("{}h{:02}m", s / 3600, s / 60 % 60)
    }
}

/// The render loop: wakes every tick (or at the stop), shows the stage changes since the last
/// tick, then the current fraction.
fn render(s: &Shared, mode: ProgressMode) {
    let mut out: Box<dyn Sink> = match mode {
        ProgressMode::Plain | ProgressMode::Json => Box::new(Lines {
            json: mode == ProgressMode::Json,
            stage: String::new(),
            last: None,
        }),
        _ => Box::new(Bar::new(s.start)),
    };
    let tick = out.tick();
    let mut stopped = lock(&s.stop);
    loop {
        let stopping = *stopped;
        drop(stopped);
        let changes = std::mem::take(&mut lock(&s.changes).1);
        for c in changes {
            out.stage(&c);
        }
        let fraction = f64::from_bits(s.fraction.load(Ordering::Relaxed));
        out.fraction(fraction, s.start.elapsed());
        if stopping {
            out.finish(s.start.elapsed());
            return;
        }
        stopped = lock(&s.stop);
        if !*stopped {
            stopped = s
                .wake
                .wait_timeout(stopped, tick)
                .map(|(g, _)| g)
                .unwrap_or_else(|p| p.into_inner().0);
        }
    }
}

/// One way of showing progress.
trait Sink {
    fn tick(&self) -> Duration;
    /// A new stage began.
    fn stage(&mut self, c: &Change);
    /// The current fraction, every tick.
    fn fraction(&mut self, fraction: f64, elapsed: Duration);
    fn finish(&mut self, elapsed: Duration);
}

/// Plain or JSON lines.
struct Lines {
    json: bool,
    stage: String,
    /// When the last line was printed.
    last: Option<Duration>,
}

impl Lines {
    fn line(&mut self, stage: &str, fraction: f64, at: Duration) {
        // A stage change stamped just before a periodic line may be drawn just after it.
        let at = self.last.map_or(at, |last| at.max(last));
        let text = if self.json {
            json!({"stage": stage, "fraction": fraction, "elapsedMs": at.as_millis() as u64})
                .to_string()
        } else {
            format!("[{:>7}] {stage} {:.0}%", human(at), fraction * 100.0)
        };
        let mut err = std::io::stderr().lock();
        let _ = writeln!(err, "{text}");
        self.last = Some(at);
    }
}

impl Sink for Lines {
    fn tick(&self) -> Duration {
        Duration::from_millis(200)
    }
    fn stage(&mut self, c: &Change) {
        self.stage.clone_from(&c.stage);
        self.line(&c.stage, c.fraction, c.at);
    }
    fn fraction(&mut self, fraction: f64, elapsed: Duration) {
        if self.last.is_some_and(|t| elapsed >= t + LINE_EVERY) {
            let stage = std::mem::take(&mut self.stage);
            self.line(&stage, fraction, elapsed);
            self.stage = stage;
        }
    }
    fn finish(&mut self, _elapsed: Duration) {}
}

/// The indicatif bar: the current stage on the bar, each finished stage as a line above it.
struct Bar {
    bar: indicatif::ProgressBar,
    /// The current stage and when it began.
    stage: Option<(String, Duration)>,
}

/// Bar positions per stage: the fraction in thousandths.
const BAR_LEN: u64 = 1000;

impl Bar {
    fn new(start: Instant) -> Bar {
        // A `term_like` target draws whether or not stderr is a terminal (`--progress bar`).
        let target =
            indicatif::ProgressDrawTarget::term_like_with_hz(Box::new(console::Term::stderr()), 10);
        let bar = indicatif::ProgressBar::with_draw_target(Some(BAR_LEN), target)
            .with_elapsed(start.elapsed());
        if let Ok(style) = indicatif::ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] [{bar:20}] {percent:>3}% ETA {eta:<4} {wide_msg}",
        ) {
            bar.set_style(style.progress_chars("=> "));
        }
        Bar { bar, stage: None }
    }

    /// Prints the finished stage above the bar, with its duration.
    fn close_stage(&mut self, until: Duration) {
        if let Some((stage, since)) = self.stage.take() {
            self.bar.println(format!(
                "  {stage} ({})",
                human(until.saturating_sub(since))
            ));
        }
    }
}

impl Sink for Bar {
    fn tick(&self) -> Duration {
        Duration::from_millis(100)
    }
    fn stage(&mut self, c: &Change) {
        self.close_stage(c.at);
        self.stage = Some((c.stage.clone(), c.at));
        self.bar.set_message(c.stage.clone());
        self.bar.reset_eta();
        self.bar.set_position((c.fraction * BAR_LEN as f64) as u64);
    }
    fn fraction(&mut self, fraction: f64, _elapsed: Duration) {
        self.bar.set_position((fraction * BAR_LEN as f64) as u64);
    }
    fn finish(&mut self, elapsed: Duration) {
        // Clear the bar first: what stays on the screen is one clean line per stage.
        self.bar.finish_and_clear();
        let done = self.stage.as_ref().is_some_and(|(s, _)| s == DONE);
        if done {
            let _ = writeln!(std::io::stderr(), "finished in {}", human(elapsed));
        }
    }
}

/// A reader or writer that reports how far through `total` bytes it is, as `stage`: for reading
/// an input file, uploading and downloading.
pub struct Counted<T> {
    inner: T,
    pos: u64,
    total: u64,
    stage: String,
    progress: ProgressHandle,
}

impl<T> Counted<T> {
    pub fn new(inner: T, total: u64, stage: String, progress: ProgressHandle) -> Counted<T> {
        progress.report(0.0, &stage);
        Counted {
            inner,
            pos: 0,
            total,
            stage,
            progress,
        }
    }

    fn advance(&mut self, to: u64) {
        self.pos = to;
        if self.total > 0 {
            self.progress
                .report(self.pos as f64 / self.total as f64, &self.stage);
        }
    }

    pub fn into_inner(self) -> T {
        self.inner
    }
}

impl<T: Read> Read for Counted<T> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = self.inner.read(buf)?;
        self.advance(self.pos + n as u64);
        Ok(n)
    }
}

impl<T: Seek> Seek for Counted<T> {
    fn seek(&mut self, to: SeekFrom) -> std::io::Result<u64> {
        let p = self.inner.seek(to)?;
        self.advance(p);
        Ok(p)
    }
}

impl<T: Write> Write for Counted<T> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.advance(self.pos + n as u64);
        Ok(n)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}
