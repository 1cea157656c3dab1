//! Sweeps: an experiment grid as one file (`sweeps/*.toml`), planned into cells, each one `fbm train` run.
//!
//! A sweep file names a base config and axes; the cells are the product of the axes' values, minus the
//! exclusions, each a resolved config with a stable name (`method=fb__domain=walker__seed=0`):
//!
//! ```toml
//! description = "what the grid is"
//! config = "../configs/{domain}_{occlusion}.toml"   # every cell's config file; {axis} takes the cell's label
//! set = { "run.steps" = 1000000 }                    # overrides of every cell (section.key = value)
//!
//! [[axis]]                      # a key and its values
//! key = "run.seed"              # the axis is named after the key's last part (`seed`) unless `name` says
//! values = [0, 1, 2, 3, 4]
//!
//! [[axis]]                      # a label axis: no key, its labels fill the {domain} of config paths
//! name = "domain"
//! values = ["walker", "cheetah"]
//!
//! [[axis]]                      # zipped keys: each value sets every key, in order
//! name = "occlusion"
//! keys = ["env.occlusion_f", "env.occlusion_b"]
//! values = [["noisy:0.2", "noisy:0.2"], ["flickering:0.2", "flickering:0.2"]]
//! labels = ["noisy", "flickering"]
//!
//! [[axis]]                      # variants: a label, optionally a config file of their own and overrides
//! name = "method"
//! variant = [
//!   { label = "fb" },
//!   { label = "hilp", config = "../configs/hilp/{domain}_{occlusion}.toml" },
//!   { label = "fb_stack", set = { "run.method" = "fb_stack" } },
//! ]
//!
//! [[exclude]]                   # cells whose labels match every entry are left out
//! method = "fb_stack"
//! domain = ["cheetah"]
//! ```
//!
//! A sweep directory (`runs/sweeps/<name>/` by default) holds `plan.json` (the cells, frozen when the sweep
//! is first run or written for Slurm) and `cells/<cell>/`: the cell's `config.toml`, its `train.log` (the
//! `fbm train` process's output), `failed.json` after a failed attempt, a `lock` held while it runs, and
//! `run/`, its run directory. A cell's state is read from these files alone ([`cell`]).

pub mod cell;
pub mod plan;
pub mod results;
pub mod slurm;

pub use plan::{Plan, PlanCell, is_sweep_dir, run_dirs};

use std::path::{Path, PathBuf};

use serde::Deserialize;

#[derive(Debug, thiserror::Error)]
pub enum SweepError {
    #[error("{path}: {msg}")]
    Invalid { path: PathBuf, msg: String },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
}

pub(crate) fn invalid(path: &Path, msg: impl Into<String>) -> SweepError {
    SweepError::Invalid {
        path: path.to_path_buf(),
        msg: msg.into(),
    }
}

pub(crate) fn io(path: &Path, source: std::io::Error) -> SweepError {
    SweepError::Io {
        path: path.to_path_buf(),
        source,
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct SweepFile {
    #[serde(default)]
    description: String,
    #[serde(default)]
    config: Option<String>,
    #[serde(default)]
    set: toml::Table,
    #[serde(default)]
    axis: Vec<AxisFile>,
    #[serde(default)]
    exclude: Vec<toml::Table>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct AxisFile {
    name: Option<String>,
    key: Option<String>,
    keys: Option<Vec<String>>,
    values: Option<Vec<toml::Value>>,
    labels: Option<Vec<String>>,
    variant: Option<Vec<VariantFile>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct VariantFile {
    label: String,
    #[serde(default)]
    config: Option<String>,
    #[serde(default)]
    set: toml::Table,
}

/// One value of an axis: its label, and what it sets.
#[derive(Clone, Debug, PartialEq)]
pub struct Variant {
    pub label: String,
    /// A config file of its own (a template, relative to the sweep file), replacing the sweep's.
    pub config: Option<String>,
    /// `(section.key, value)` overrides.
    pub set: Vec<(String, toml::Value)>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Axis {
    pub name: String,
    pub variants: Vec<Variant>,
}

/// A parsed sweep file.
#[derive(Clone, Debug)]
pub struct Sweep {
    pub path: PathBuf,
    /// The file's stem: the default output folder is `runs/sweeps/<name>`.
    pub name: String,
    pub description: String,
    pub config: Option<String>,
    pub set: Vec<(String, toml::Value)>,
    pub axes: Vec<Axis>,
    /// Each exclusion: (axis, labels) pairs that must all match.
    pub exclude: Vec<Vec<(String, Vec<String>)>>,
}

/// One cell of a sweep, before its config is resolved.
#[derive(Clone, Debug, PartialEq)]
pub struct Cell {
    /// `axis=label` pairs joined by `__`, in axis order.
    pub name: String,
    pub labels: Vec<(String, String)>,
    pub config: PathBuf,
    pub set: Vec<(String, toml::Value)>,
}

/// A label as it reads in a cell name: the value's text, with anything but `A-Za-z0-9._+-` made `-`.
fn label_of(v: &toml::Value) -> String {
    let text = match v {
        toml::Value::String(s) => s.clone(),
        toml::Value::Array(a) => a.iter().map(label_of).collect::<Vec<_>>().join("+"),
        other => other.to_string(),
    };
    clean_label(&text)
}

fn clean_label(s: &str) -> String {
    s.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || "._+-".contains(c) {
                c
            } else {
                '-'
            }
        })
        .collect()
}

/// `sweeps/../configs/x.toml` as `configs/x.toml` (without touching the file system).
fn lexical(p: &Path) -> PathBuf {
    use std::path::Component;
    let mut out = PathBuf::new();
    for c in p.components() {
        match c {
            Component::CurDir => {}
            Component::ParentDir
                if matches!(out.components().next_back(), Some(Component::Normal(_))) =>
            {
                out.pop();
            }
            c => out.push(c),
        }
    }
    out
}

/// `{ "a.b" = v, c = { d = w } }` as `[("a.b", v), ("c.d", w)]`.
fn flatten(prefix: &str, t: &toml::Table, out: &mut Vec<(String, toml::Value)>) {
    for (k, v) in t {
        let key = if prefix.is_empty() {
            k.clone()
        } else {
            format!("{prefix}.{k}")
        };
        match v {
            toml::Value::Table(inner) => flatten(&key, inner, out),
            v => out.push((key, v.clone())),
        }
    }
}

fn flat(t: &toml::Table) -> Vec<(String, toml::Value)> {
    let mut out = Vec::new();
    flatten("", t, &mut out);
    out
}

impl Sweep {
    pub fn load(path: &Path) -> Result<Sweep, SweepError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| invalid(path, format!("cannot read the sweep file: {e}")))?;
        Self::parse(&text, path)
    }

    pub fn parse(text: &str, path: &Path) -> Result<Sweep, SweepError> {
        let f: SweepFile = toml::from_str(text)
            .map_err(|e| invalid(path, format!("not a valid sweep file: {}", e.message())))?;
        let mut axes: Vec<Axis> = Vec::new();
        for (i, a) in f.axis.into_iter().enumerate() {
            let axis = Self::axis(a, i, path)?;
            if axes.iter().any(|b| b.name == axis.name) {
                return Err(invalid(
                    path,
                    format!("two axes are named '{}': name one of them", axis.name),
                ));
            }
            axes.push(axis);
        }
        let mut exclude = Vec::new();
        for (i, t) in f.exclude.iter().enumerate() {
            let mut rule = Vec::new();
            for (k, v) in t {
                let Some(axis) = axes.iter().find(|a| &a.name == k) else {
                    return Err(invalid(
                        path,
                        format!("exclude #{}: no axis is named '{k}'", i + 1),
                    ));
                };
                let labels: Vec<String> = match v {
                    toml::Value::Array(a) => a.iter().map(label_of).collect(),
                    v => vec![label_of(v)],
                };
                if let Some(l) = labels
                    .iter()
                    .find(|l| !axis.variants.iter().any(|v| &v.label == *l))
                {
                    return Err(invalid(
                        path,
                        format!("exclude #{}: axis '{k}' has no value labelled '{l}'", i + 1),
                    ));
                }
                rule.push((k.clone(), labels));
            }
            exclude.push(rule);
        }
        let name = path
            .file_stem()
            .map(|s| clean_label(&s.to_string_lossy()))
            .unwrap_or_else(|| "sweep".into());
        Ok(Sweep {
            path: path.to_path_buf(),
            name,
            description: f.description,
            config: f.config,
            set: flat(&f.set),
            axes,
            exclude,
        })
    }

    fn axis(a: AxisFile, i: usize, path: &Path) -> Result<Axis, SweepError> {
        let which = |msg: &str| {
            invalid(
                path,
                format!(
                    "axis #{} ({}): {msg}",
                    i + 1,
                    a.name.as_deref().or(a.key.as_deref()).unwrap_or("unnamed")
                ),
            )
        };
        let forms = [a.key.is_some(), a.keys.is_some(), a.variant.is_some()]
            .iter()
            .filter(|&&x| x)
            .count();
        if forms > 1 {
            return Err(which("give one of `key`, `keys` or `variant`"));
        }
        let name = match (&a.name, &a.key) {
            (Some(n), _) => n.clone(),
            (None, Some(k)) => k.rsplit('.').next().unwrap_or(k).to_string(),
            (None, None) => return Err(which("give it a `name`")),
        };
        if name.is_empty() || name.contains(['=', '/', '{', '}']) || name.contains("__") {
            return Err(which(
                "its name may not be empty or hold '=', '/', '{', '}' or '__'",
            ));
        }
        let variants: Vec<Variant> = if let Some(vs) = a.variant {
            if a.values.is_some() || a.labels.is_some() {
                return Err(which("a variant axis takes no `values` or `labels`"));
            }
            vs.into_iter()
                .map(|v| Variant {
                    label: clean_label(&v.label),
                    config: v.config,
                    set: flat(&v.set),
                })
                .collect()
        } else {
            let values = a
                .values
                .ok_or_else(|| which("give its `values` (or `variant` tables)"))?;
            let labels: Vec<String> = match &a.labels {
                Some(l) if l.len() != values.len() => {
                    return Err(which(&format!(
                        "{} labels for {} values",
                        l.len(),
                        values.len()
                    )));
                }
                Some(l) => l.iter().map(|l| clean_label(l)).collect(),
                None => values.iter().map(label_of).collect(),
            };
            let mut out = Vec::new();
            for (v, label) in values.into_iter().zip(labels) {
                let set = match (&a.key, &a.keys) {
                    (Some(k), _) => vec![(k.clone(), v)],
                    (None, Some(keys)) => match v {
                        toml::Value::Array(items) if items.len() == keys.len() => {
                            keys.iter().cloned().zip(items).collect()
                        }
                        _ => {
                            return Err(which(&format!(
                                "each value of a zipped axis is a list of {} (one per key)",
                                keys.len()
                            )));
                        }
                    },
                    (None, None) => Vec::new(),
                };
                out.push(Variant {
                    label,
                    config: None,
                    set,
                });
            }
            out
        };
        if variants.is_empty() {
            return Err(which("it has no values"));
        }
        for (j, v) in variants.iter().enumerate() {
            if v.label.is_empty() {
                return Err(which("a label is empty"));
            }
            if variants[..j].iter().any(|w| w.label == v.label) {
                return Err(which(&format!("two values are labelled '{}'", v.label)));
            }
        }
        Ok(Axis { name, variants })
    }

    /// Fills `{axis}` placeholders of a template with the cell's labels.
    fn fill(&self, template: &str, labels: &[(String, String)]) -> Result<String, SweepError> {
        let mut out = String::new();
        let mut rest = template;
        while let Some(open) = rest.find('{') {
            out.push_str(&rest[..open]);
            let close = rest[open..]
                .find('}')
                .ok_or_else(|| invalid(&self.path, format!("'{template}': an unclosed '{{'")))?;
            let key = &rest[open + 1..open + close];
            let (_, label) = labels.iter().find(|(a, _)| a == key).ok_or_else(|| {
                invalid(
                    &self.path,
                    format!("'{template}': no axis is named '{key}'"),
                )
            })?;
            out.push_str(label);
            rest = &rest[open + close + 1..];
        }
        out.push_str(rest);
        Ok(out)
    }

    /// The cells, in order (the first axis outermost), exclusions left out.
    pub fn cells(&self) -> Result<Vec<Cell>, SweepError> {
        let mut out = Vec::new();
        let sizes: Vec<usize> = self.axes.iter().map(|a| a.variants.len()).collect();
        let total: usize = sizes.iter().product();
        let base = self.path.parent().unwrap_or(Path::new(""));
        for n in 0..total {
            // mixed-radix digits of n, the last axis fastest
            let mut digits = vec![0; sizes.len()];
            let mut r = n;
            for (d, &s) in digits.iter_mut().zip(&sizes).rev() {
                *d = r % s;
                r /= s;
            }
            let picked: Vec<&Variant> = self
                .axes
                .iter()
                .zip(&digits)
                .map(|(a, &d)| &a.variants[d])
                .collect();
            let labels: Vec<(String, String)> = self
                .axes
                .iter()
                .zip(&picked)
                .map(|(a, v)| (a.name.clone(), v.label.clone()))
                .collect();
            let excluded = self.exclude.iter().any(|rule| {
                rule.iter().all(|(axis, allowed)| {
                    labels.iter().any(|(a, l)| a == axis && allowed.contains(l))
                })
            });
            if excluded {
                continue;
            }
            let mut config = self.config.clone();
            for (a, v) in self.axes.iter().zip(&picked) {
                if let Some(c) = &v.config {
                    if config.is_some() && config != self.config {
                        return Err(invalid(
                            &self.path,
                            format!(
                                "two axes give cell {} a config file (the second is axis '{}')",
                                Self::cell_name(&labels),
                                a.name
                            ),
                        ));
                    }
                    config = Some(c.clone());
                }
            }
            let config = config.ok_or_else(|| {
                invalid(
                    &self.path,
                    format!(
                        "cell {} has no config file: give the sweep a `config`",
                        Self::cell_name(&labels)
                    ),
                )
            })?;
            let config = lexical(&base.join(self.fill(&config, &labels)?));
            let mut set = self.set.clone();
            for v in &picked {
                set.extend(v.set.iter().cloned());
            }
            for (_, v) in set.iter_mut() {
                if let toml::Value::String(s) = v {
                    *s = self.fill(s, &labels)?;
                }
            }
            out.push(Cell {
                name: Self::cell_name(&labels),
                labels,
                config,
                set,
            });
        }
        Ok(out)
    }

    fn cell_name(labels: &[(String, String)]) -> String {
        if labels.is_empty() {
            return "all".into();
        }
        labels
            .iter()
            .map(|(a, l)| format!("{a}={l}"))
            .collect::<Vec<_>>()
            .join("__")
    }

    /// The cells with their configs resolved (`overrides` are `--set` ones for every cell).
    pub fn plan(&self, overrides: &[String]) -> Result<Plan, SweepError> {
        let cwd = std::env::current_dir().map_err(|e| io(Path::new("."), e))?;
        let cells = self
            .cells()?
            .into_iter()
            .map(|c| PlanCell::resolve(c, overrides))
            .collect();
        Ok(Plan {
            name: self.name.clone(),
            description: self.description.clone(),
            sweep: self.path.clone(),
            cwd,
            overrides: overrides.to_vec(),
            cells,
        })
    }
}
