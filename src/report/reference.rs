//! A published table to set beside a report's (`fbm report --reference FILE`): the paper's Table 3 is
//! `results/paper/table3.csv`.
//!
//! File: a CSV with a header holding (in any order) `method,domain,setting,task,mean`, optionally `std`, one
//! row per published cell. `task` is a registry task name (`walker_stand`), or `overall` for the group's
//! all-task score, which goes beside the group's IQM row. An oracle on true states has setting `none`, as
//! fbm's own MDP runs do.

use std::collections::BTreeMap;
use std::path::Path;

use super::ReportError;
use super::load::{finite, input, read_csv_opt};

/// A published cell: its mean and, where given, its standard deviation over seeds.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Published {
    pub mean: f64,
    pub std: Option<f64>,
}

/// A published table, keyed by (method, domain, setting, task).
#[derive(Clone, Debug, PartialEq)]
pub struct Reference {
    /// The file as given, printed above the table that cites it.
    pub label: String,
    pub cells: BTreeMap<(String, String, String, String), Published>,
}

impl Reference {
    pub fn get(&self, method: &str, domain: &str, setting: &str, task: &str) -> Option<Published> {
        self.cells
            .get(&(method.into(), domain.into(), setting.into(), task.into()))
            .copied()
    }

    /// The reference in the units of a report normalised by `oracle` (`--normalise-by`): each published
    /// cell divided by the published oracle's mean of the same domain and task, in the setting
    /// `report::oracle_setting` picks (the same one, else the oracle's only one on that domain: the paper's
    /// Table 3's `none`), as the report matches its own groups; a group's `overall` row by the oracle's `overall`. A standard deviation is
    /// divided by the same mean. Cells without a published oracle counterpart are left out. The paper
    /// aggregates normalised task scores by an IQM over seeds and tasks, which its table does not hold, so an
    /// `overall` ratio is its all-task score over its oracle's, not that IQM.
    pub fn normalised_by(&self, oracle: &str) -> Reference {
        let mut oracle_settings: BTreeMap<&str, Vec<&str>> = BTreeMap::new();
        for (m, d, s, _) in self.cells.keys() {
            if m == oracle {
                let v = oracle_settings.entry(d.as_str()).or_default();
                if !v.contains(&s.as_str()) {
                    v.push(s.as_str());
                }
            }
        }
        let divisor = |d: &str, s: &str, t: &str| -> Option<f64> {
            let settings = oracle_settings.get(d).map_or(&[][..], Vec::as_slice);
            let os = super::oracle_setting(settings, s)?;
            self.get(oracle, d, os, t)
                .map(|p| p.mean)
                .filter(|m| *m > 0.0)
        };
        let cells = self
            .cells
            .iter()
            .filter_map(|((m, d, s, t), p)| {
                let o = divisor(d, s, t)?;
                let q = Published {
                    mean: p.mean / o,
                    std: p.std.map(|sd| sd / o),
                };
                Some(((m.clone(), d.clone(), s.clone(), t.clone()), q))
            })
            .collect();
        Reference {
            label: format!("{}, divided by its {oracle}", self.label),
            cells,
        }
    }
}

/// The task name of a group's all-task score in a reference file.
pub const OVERALL: &str = "overall";

/// Reads a reference file; refuses a cell given twice.
pub fn read_reference_csv(path: &Path) -> Result<Reference, ReportError> {
    let rows = read_csv_opt(
        path,
        &["method", "domain", "setting", "task", "mean"],
        &["std"],
    )?;
    let mut cells = BTreeMap::new();
    for (line, f, opt) in rows {
        let mean = finite(path, line, "mean", &f[4])?;
        let std = match opt[0].as_deref() {
            None | Some("") => None,
            Some(s) => Some(finite(path, line, "std", s)?),
        };
        let key = (f[0].clone(), f[1].clone(), f[2].clone(), f[3].clone());
        if cells.insert(key, Published { mean, std }).is_some() {
            return Err(input(
                path,
                line,
                format!(
                    "{} {} {} {} is given a second time (one row per published cell)",
                    f[0], f[1], f[2], f[3]
                ),
            ));
        }
    }
    Ok(Reference {
        label: path.display().to_string(),
        cells,
    })
}
