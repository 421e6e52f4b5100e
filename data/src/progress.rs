//! The progress bar long jobs show (decoding, converting, repairing, training, recording,
//! rollouts), on stderr. On a terminal it is indicatif's bar; when stderr is a file or a pipe (a
//! log, CI) the same line is printed plainly every few seconds instead, so a long job in a log
//! still says how far it is.

use std::io::IsTerminal;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle, TermLike};

/// How often the plain line is printed when stderr is not a terminal.
pub const PLAIN_EVERY: Duration = Duration::from_secs(5);

pub fn bar(len: u64, unit: &str, message: impl Into<String>) -> ProgressBar {
    let template =
        format!("{{msg}} [{{bar:30}}] {{pos}}/{{len}} {unit} ({{per_sec}}, ETA {{eta}})");
    let style =
        ProgressStyle::with_template(&template).unwrap_or_else(|_| ProgressStyle::default_bar());
    let target = if std::io::stderr().is_terminal() {
        ProgressDrawTarget::stderr()
    } else {
        ProgressDrawTarget::term_like_with_hz(Box::new(PlainLines::default()), 1)
    };
    let b = ProgressBar::with_draw_target(Some(len), target).with_style(style);
    b.set_message(message.into());
    b
}

/// A "terminal" that prints the bar's current line to stderr at most every [`PLAIN_EVERY`].
#[derive(Debug, Default)]
struct PlainLines {
    state: Mutex<(String, Option<Instant>)>,
}

impl PlainLines {
    fn with<R>(&self, f: impl FnOnce(&mut (String, Option<Instant>)) -> R) -> R {
        let mut g = self.state.lock().unwrap_or_else(|p| p.into_inner());
        f(&mut g)
    }
}

impl TermLike for PlainLines {
    fn width(&self) -> u16 {
        120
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
        // indicatif also writes "\r" and blank lines to reposition: only text replaces the line.
        let s = s.trim();
        if !s.is_empty() {
            self.with(|(line, _)| {
                line.clear();
                line.push_str(s);
            });
        }
        Ok(())
    }

    fn clear_line(&self) -> std::io::Result<()> {
        Ok(())
    }

    fn flush(&self) -> std::io::Result<()> {
        self.with(|(line, last)| {
            if !line.is_empty() && last.is_none_or(|t| t.elapsed() >= PLAIN_EVERY) {
                eprintln!("{line}");
                *last = Some(Instant::now());
            }
        });
        Ok(())
    }
}
