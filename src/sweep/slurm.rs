//! `fbm sweep slurm`: a sweep as one Slurm job array, one array task per cell. A task runs `fbm sweep cell`,
//! which resumes its cell from the latest checkpoint when the task runs again (requeued after a preemption or
//! a node failure, or resubmitted with `sbatch --array=K`), and does nothing for a cell already done.

use std::path::Path;

use super::Plan;

/// `#SBATCH` settings of the array.
#[derive(Clone, Debug, Default)]
pub struct SlurmOptions {
    pub partition: Option<String>,
    /// Wall-clock limit per task (`--time`, e.g. `2-00:00:00`).
    pub time: Option<String>,
    /// CPUs per task (`--cpus-per-task`).
    pub cpus: u32,
    /// GPUs per task (`--gpus`), for `run.backend = "wgpu"` cells.
    pub gpus: Option<u32>,
    /// Memory per task (`--mem`, e.g. `16G`).
    pub mem: Option<String>,
    /// At most this many tasks at once (`--array=...%N`).
    pub max_running: Option<u32>,
}

/// `0-3,5,7-9`: indices as Slurm array ranges.
pub fn ranges(indices: &[usize]) -> String {
    let mut out: Vec<String> = Vec::new();
    let mut i = 0;
    while i < indices.len() {
        let mut j = i;
        while j + 1 < indices.len() && indices[j + 1] == indices[j] + 1 {
            j += 1;
        }
        out.push(if i == j {
            indices[i].to_string()
        } else {
            format!("{}-{}", indices[i], indices[j])
        });
        i = j + 1;
    }
    out.join(",")
}

fn quote(p: &Path) -> String {
    format!("'{}'", p.display().to_string().replace('\'', r"'\''"))
}

/// The sbatch script of a sweep directory `dir` (absolute) whose plan is `plan`; `indices` are the cells it
/// runs (the plan's valid ones); `exe` is the fbm binary the tasks run.
pub fn script(exe: &Path, dir: &Path, plan: &Plan, indices: &[usize], o: &SlurmOptions) -> String {
    let mut s = String::from("#!/bin/bash\n");
    let mut sb = |k: &str, v: String| s.push_str(&format!("#SBATCH --{k}={v}\n"));
    sb("job-name", format!("fbm-{}", plan.name));
    let throttle = o.max_running.map(|n| format!("%{n}")).unwrap_or_default();
    sb("array", format!("{}{throttle}", ranges(indices)));
    sb("output", format!("{}/slurm/%A_%a.out", dir.display()));
    sb("open-mode", "append".into());
    sb("chdir", plan.cwd.display().to_string());
    sb("cpus-per-task", o.cpus.max(1).to_string());
    if let Some(p) = &o.partition {
        sb("partition", p.clone());
    }
    if let Some(t) = &o.time {
        sb("time", t.clone());
    }
    if let Some(g) = o.gpus {
        sb("gpus", g.to_string());
    }
    if let Some(m) = &o.mem {
        sb("mem", m.clone());
    }
    s.push_str("#SBATCH --requeue\n");
    s.push_str(&format!(
        "# fbm sweep {}: {} cells, one array task each (the index of a cell in {}/plan.json).\n\
         # A task that runs again resumes its cell from its latest checkpoint; a done cell is left as it is.\n\
         # Resubmit one cell: sbatch --array=K {}/slurm/array.sbatch\n",
        plan.name,
        indices.len(),
        dir.display(),
        dir.display()
    ));
    s.push_str("export RAYON_NUM_THREADS=\"${SLURM_CPUS_PER_TASK:-1}\"\n");
    s.push_str(&format!(
        "exec {} sweep cell --dir {} --index \"$SLURM_ARRAY_TASK_ID\"\n",
        quote(exe),
        quote(dir)
    ));
    s
}
