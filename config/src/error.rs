//! Configuration errors: each names the file, the key and what is allowed.

/// Result alias of this crate.
pub type ConfigResult<T> = Result<T, ConfigError>;

/// Why a configuration file was rejected.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("{file}: cannot read: {error}")]
    Read {
        /// The file.
        file: String,
        /// The underlying I/O error (in the message, not a separate cause, so it is said once).
        error: std::io::Error,
    },
    /// The file is larger than any configuration (a device node, the wrong file).
    #[error("{file}: larger than {limit} bytes; not a configuration file")]
    TooLarge {
        /// The file.
        file: String,
        /// [`crate::MAX_CONFIG_BYTES`].
        limit: u64,
    },
    /// The file is not valid TOML, or a key is unknown or of the wrong type.
    #[error("{file}: line {line}, column {column}: key `{key}`: {message}")]
    Parse {
        /// The file.
        file: String,
        /// 1-based line of the offending text.
        line: usize,
        /// 1-based column of the offending text.
        column: usize,
        /// Dotted path of the key, e.g. `source.fps`.
        key: String,
        /// What is wrong.
        message: String,
    },
    /// Keys whose values are out of their allowed range, or inconsistent with each other.
    #[error("{}", render_invalid(file, problems))]
    Invalid {
        /// The file.
        file: String,
        /// One entry per offending key.
        problems: Vec<Problem>,
    },
    /// The configuration would need more memory than `limits.max_memory_mib` allows.
    #[error("{file}: needs an estimated {estimate}; over the limit of {limit_mib} MiB (limits.max_memory_mib{}); lower the keys named", if *.from_machine { ", here half of this machine's memory" } else { "" })]
    Memory {
        /// The file.
        file: String,
        /// The estimate, part by part with the keys that drive each.
        estimate: crate::memory::Estimate,
        /// The limit that applied.
        limit_mib: u64,
        /// True when the limit is the default share of the machine's memory.
        from_machine: bool,
    },
}

/// One key whose value is not allowed.
#[derive(Debug, Clone, PartialEq)]
pub struct Problem {
    /// Dotted path of the key.
    pub key: String,
    /// The value found, as written in TOML.
    pub value: String,
    /// What is allowed.
    pub allowed: String,
}

fn render_invalid(file: &str, problems: &[Problem]) -> String {
    problems
        .iter()
        .map(|p| format!("{file}: key `{}` = {} is out of range; allowed: {}", p.key, p.value, p.allowed))
        .collect::<Vec<_>>()
        .join("\n")
}

/// Turns a deserialisation error into one that names the key and its line.
pub(crate) fn parse_error(file: &str, text: &str, err: serde_path_to_error::Error<toml::de::Error>) -> ConfigError {
    let mut key = err.path().to_string();
    let inner = err.into_inner();
    let mut message = inner.message().trim().to_string();
    // serde reports an unknown field by the table that holds it; name the key itself.
    if let Some(rest) = message.strip_prefix("unknown field `")
        && let Some((field, expected)) = rest.split_once('`')
    {
        if !key.ends_with(field) {
            key = if key == "." || key.is_empty() { field.to_string() } else { format!("{key}.{field}") };
        }
        message = format!("unknown key{}", expected.replacen(", expected", "; allowed:", 1));
    }
    for (rust, human) in [
        ("expected usize", "expected a whole number"),
        ("expected u64", "expected a whole number"),
        ("expected u32", "expected a whole number"),
        ("expected u8", "expected a whole number from 0 to 255"),
        ("expected f64", "expected a number"),
    ] {
        if let Some(stripped) = message.strip_suffix(rust) {
            message = format!("{stripped}{human}");
        }
    }
    if key == "." || key.is_empty() {
        key = "(top level)".into();
    }
    let (line, column) = match inner.span() {
        Some(span) => line_col(text, span.start),
        None => (1, 1),
    };
    ConfigError::Parse { file: file.to_string(), line, column, key, message }
}

fn line_col(text: &str, offset: usize) -> (usize, usize) {
    let before = &text[..offset.min(text.len())];
    let line = before.matches('\n').count() + 1;
    let column = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
    (line, column)
}
