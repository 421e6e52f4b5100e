//! The progress bar long data jobs show (decoding, converting, repairing), on stderr.

use indicatif::{ProgressBar, ProgressStyle};

pub fn bar(len: u64, unit: &str, message: impl Into<String>) -> ProgressBar {
    let template =
        format!("{{msg}} [{{bar:30}}] {{pos}}/{{len}} {unit} ({{per_sec}}, ETA {{eta}})");
    let style =
        ProgressStyle::with_template(&template).unwrap_or_else(|_| ProgressStyle::default_bar());
    let b = ProgressBar::new(len).with_style(style);
    b.set_message(message.into());
    b
}
