//! Small helpers shared by the subcommands: atomic writes and progress bars.

use std::io::{IsTerminal, Write};
use std::path::Path;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};

/// Write `bytes` to `path` atomically: a temporary file in the same folder, fsync, then rename.
/// A crash leaves either the old file or the new one, never a torn one.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    std::fs::create_dir_all(dir).with_context(|| format!("creating folder {}", dir.display()))?;
    let name = path.file_name().with_context(|| format!("{} has no file name", path.display()))?;
    let tmp = dir.join(format!(".{}.tmp{}", name.to_string_lossy(), std::process::id()));
    {
        let mut f = std::fs::File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
        f.write_all(bytes).with_context(|| format!("writing {}", tmp.display()))?;
        f.sync_all().with_context(|| format!("syncing {}", tmp.display()))?;
    }
    std::fs::rename(&tmp, path)
        .with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))?;
    Ok(())
}

/// Fail fast before a long computation: make `dir` (and its parents) when missing and check that a
/// file can be created in it (a probe file, removed at once).
pub fn ensure_writable_dir(dir: &Path) -> Result<()> {
    let dir = if dir.as_os_str().is_empty() { Path::new(".") } else { dir };
    anyhow::ensure!(!dir.is_file(), "output folder {} is an existing file", dir.display());
    std::fs::create_dir_all(dir).with_context(|| format!("creating output folder {}", dir.display()))?;
    let probe = dir.join(format!(".dexdeform-probe{}", std::process::id()));
    std::fs::File::create(&probe)
        .with_context(|| format!("output folder {} is not writable", dir.display()))?;
    std::fs::remove_file(&probe).ok();
    Ok(())
}

/// Fail fast for an output file: not an existing folder, and its folder made and writable
/// ([`ensure_writable_dir`]).
pub fn ensure_output_file(path: &Path) -> Result<()> {
    anyhow::ensure!(!path.is_dir(), "output {} is an existing folder; expected a file path", path.display());
    anyhow::ensure!(path.file_name().is_some(), "output {} has no file name", path.display());
    ensure_writable_dir(path.parent().unwrap_or(Path::new(".")))
}

/// Fail fast for an input folder: it must exist and be a folder (a mistyped path is an error, not an
/// empty folder made and used). `hint` ends the message (may be empty).
pub fn ensure_input_dir(dir: &Path, flag: &str, hint: &str) -> Result<()> {
    anyhow::ensure!(
        dir.is_dir(),
        "{flag} {}: {}{hint}",
        dir.display(),
        if dir.exists() { "not a folder" } else { "no such folder" }
    );
    Ok(())
}

/// Seconds between two plain progress lines when stderr is not a terminal.
const PLAIN_EVERY: Duration = Duration::from_secs(5);

/// A progress bar with the project's style on a terminal; when stderr is not one (logs, pipes), a
/// plain line such as `plan 40/250 12s eta 65s` to stderr at most every [`PLAIN_EVERY`].
pub fn progress(len: u64, what: &str) -> indicatif::ProgressBar {
    if std::io::stderr().is_terminal() {
        let pb = indicatif::ProgressBar::new(len);
        pb.set_style(
            indicatif::ProgressStyle::with_template(
                "{msg:>12} [{bar:40}] {pos}/{len} {elapsed_precise} eta {eta}",
            )
            .expect("valid template")
            .progress_chars("=> "),
        );
        pb.set_message(what.to_string());
        return pb;
    }
    let target = indicatif::ProgressDrawTarget::term_like_with_hz(
        Box::new(PlainLines::new(std::io::stderr(), PLAIN_EVERY)),
        1,
    );
    let pb = indicatif::ProgressBar::with_draw_target(Some(len), target);
    pb.set_style(
        indicatif::ProgressStyle::with_template("{msg} {pos}/{len} {elapsed} eta {eta}")
            .expect("valid template"),
    );
    pb.set_message(what.to_string());
    pb
}

/// When the next line is due: at once the first time, then `every` after the last one written.
#[derive(Debug)]
struct Throttle {
    every: Duration,
    last: Option<Instant>,
}

impl Throttle {
    fn due(&mut self, now: Instant) -> bool {
        let due = self.last.is_none_or(|t| now.saturating_duration_since(t) >= self.every);
        if due {
            self.last = Some(now);
        }
        due
    }
}

/// indicatif's drawing surface for non-terminals: keeps the text of the frame being drawn and writes
/// it as one plain line when a frame is flushed and the [`Throttle`] says a line is due; cursor
/// moves and clears are ignored.
#[derive(Debug)]
struct PlainLines<W: Write + Send + std::fmt::Debug> {
    state: Mutex<(W, String, Throttle)>,
}

impl<W: Write + Send + std::fmt::Debug> PlainLines<W> {
    fn new(out: W, every: Duration) -> Self {
        Self { state: Mutex::new((out, String::new(), Throttle { every, last: None })) }
    }

    fn flush_at(&self, now: Instant) -> std::io::Result<()> {
        let mut g = self.state.lock().unwrap_or_else(|e| e.into_inner());
        let (out, line, throttle) = &mut *g;
        let text = line.trim().to_string();
        line.clear();
        if !text.is_empty() && throttle.due(now) {
            writeln!(out, "{text}")?;
            out.flush()?;
        }
        Ok(())
    }
}

impl<W: Write + Send + std::fmt::Debug> indicatif::TermLike for PlainLines<W> {
    fn width(&self) -> u16 {
        200
    }
    fn move_cursor_up(&self, _: usize) -> std::io::Result<()> {
        Ok(())
    }
    fn move_cursor_down(&self, _: usize) -> std::io::Result<()> {
        Ok(())
    }
    fn move_cursor_right(&self, _: usize) -> std::io::Result<()> {
        Ok(())
    }
    fn move_cursor_left(&self, _: usize) -> std::io::Result<()> {
        Ok(())
    }
    fn write_line(&self, s: &str) -> std::io::Result<()> {
        self.write_str(s)
    }
    fn write_str(&self, s: &str) -> std::io::Result<()> {
        let mut g = self.state.lock().unwrap_or_else(|e| e.into_inner());
        if !g.1.is_empty() && !s.is_empty() {
            g.1.push(' ');
        }
        g.1.push_str(s);
        Ok(())
    }
    fn clear_line(&self) -> std::io::Result<()> {
        Ok(())
    }
    fn flush(&self) -> std::io::Result<()> {
        self.flush_at(Instant::now())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plain_progress_lines_are_throttled() {
        let t0 = Instant::now();
        let mut th = Throttle { every: Duration::from_secs(5), last: None };
        assert!(th.due(t0), "the first line is written at once");
        assert!(!th.due(t0 + Duration::from_secs(1)));
        assert!(!th.due(t0 + Duration::from_millis(4999)));
        assert!(th.due(t0 + Duration::from_secs(5)));
        assert!(!th.due(t0 + Duration::from_secs(9)), "counted from the last line written");
        assert!(th.due(t0 + Duration::from_secs(10)));

        let p = PlainLines::new(Vec::<u8>::new(), Duration::from_secs(5));
        for (i, dt) in [0u64, 1, 2, 6, 7].into_iter().enumerate() {
            indicatif::TermLike::write_str(&p, &format!("plan {i}/5")).unwrap();
            p.flush_at(t0 + Duration::from_secs(dt)).unwrap();
        }
        let out = String::from_utf8(p.state.into_inner().unwrap().0).unwrap();
        assert_eq!(out, "plan 0/5\nplan 3/5\n");
    }
}
