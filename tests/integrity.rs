//! Integrity: damaged datasets and checkpoints are refused (or, for a resume, fallen back from), never
//! trained or evaluated on. Every case is a seeded corruption of a real file: bit flips, zeroed ranges,
//! truncations and swapped blocks or files.

use crate::common;

use std::path::Path;

use common::{copy_dir, fbm, ok, strip, tiny_config, tmpdir, train, train_output};
use fbm::data::store;
use fbm::train::checkpoint;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

/// One seeded corruption of a file's bytes.
#[derive(Clone, Copy, Debug)]
enum Damage {
    /// 1–3 bits flipped at random positions in `range`.
    Flips,
    /// 1–64 bytes zeroed.
    Zeroed,
    /// The file cut short.
    Truncated,
    /// Two non-overlapping blocks of 8–256 bytes exchanged.
    SwappedBlocks,
}

const KINDS: [Damage; 4] = [
    Damage::Flips,
    Damage::Zeroed,
    Damage::Truncated,
    Damage::SwappedBlocks,
];

/// `bytes` damaged by `kind` inside `range` (a truncation cuts at a point inside it). Returns `None` when the
/// damage happens to leave the bytes unchanged (zeroing zeros, swapping equal blocks).
fn damage(
    bytes: &[u8],
    kind: Damage,
    range: std::ops::Range<usize>,
    rng: &mut StdRng,
) -> Option<Vec<u8>> {
    let mut out = bytes.to_vec();
    match kind {
        Damage::Flips => {
            for _ in 0..rng.random_range(1..=3) {
                let i = rng.random_range(range.clone());
                out[i] ^= 1 << rng.random_range(0..8);
            }
        }
        Damage::Zeroed => {
            let len = rng.random_range(1..=64).min(range.len());
            let i = rng.random_range(range.start..range.end - len + 1);
            out[i..i + len].iter_mut().for_each(|b| *b = 0);
        }
        Damage::Truncated => out.truncate(rng.random_range(range)),
        Damage::SwappedBlocks => {
            let len = rng.random_range(8..=256).min(range.len() / 2);
            let a = rng.random_range(range.start..range.end - 2 * len + 1);
            let b = rng.random_range(a + len..range.end - len + 1);
            let block = out[a..a + len].to_vec();
            out.copy_within(b..b + len, a);
            out[b..b + len].copy_from_slice(&block);
        }
    }
    (out != bytes).then_some(out)
}

/// Byte ranges of the data pages (header and values) of every column chunk of a Parquet file.
fn column_chunk_ranges(path: &Path) -> Vec<std::ops::Range<usize>> {
    use parquet::file::reader::{FileReader, SerializedFileReader};
    let r = SerializedFileReader::new(std::fs::File::open(path).unwrap()).unwrap();
    let md = r.metadata();
    let mut out = Vec::new();
    for g in 0..md.num_row_groups() {
        for c in md.row_group(g).columns() {
            let (start, len) = c.byte_range();
            out.push(start as usize..(start + len) as usize);
        }
    }
    out
}

#[derive(Debug, Default)]
struct Tally {
    refused: usize,
    /// Loaded, and bit-for-bit the original data (the damage hit bytes that carry none of it).
    intact: usize,
    unchanged: usize,
}

#[test]
fn damaged_datasets_are_refused_and_never_loaded() {
    let dir = tmpdir("integrity-data");
    let original = fbm::bench::synthetic_walker(3, 5);
    let good = dir.join("good.parquet");
    store::save(&original, &good).unwrap();
    let (back, stats) = store::load_with_stats(&good).unwrap();
    assert!(stats.checksums);
    assert_eq!(back, original);
    let bytes = std::fs::read(&good).unwrap();
    let pages = column_chunk_ranges(&good);
    let mut rng = StdRng::seed_from_u64(2026);
    let (mut anywhere, mut in_pages) = (Tally::default(), Tally::default());
    let bad = dir.join("bad.parquet");
    for trial in 0..400 {
        let kind = KINDS[trial % KINDS.len()];
        // half the cases anywhere in the file, half inside a column chunk's pages
        let (range, tally) = if trial % 8 < 4 {
            (0..bytes.len(), &mut anywhere)
        } else {
            (
                pages[rng.random_range(0..pages.len())].clone(),
                &mut in_pages,
            )
        };
        let Some(damaged) = damage(&bytes, kind, range, &mut rng) else {
            tally.unchanged += 1;
            continue;
        };
        std::fs::write(&bad, &damaged).unwrap();
        let loaded = std::panic::catch_unwind(|| store::load(&bad))
            .unwrap_or_else(|_| panic!("trial {trial} ({kind:?}): loading panicked"));
        match loaded {
            Err(e) => {
                let msg = e.to_string();
                assert!(
                    msg.starts_with(&bad.display().to_string()),
                    "trial {trial}: {msg}"
                );
                assert!(!msg.contains('\n'), "trial {trial}: not one line: {msg}");
                tally.refused += 1;
            }
            Ok(ds) => {
                assert!(
                    ds == original,
                    "trial {trial} ({kind:?}): damaged data loaded without a word"
                );
                tally.intact += 1;
            }
        }
    }
    eprintln!("dataset corruptions: anywhere {anywhere:?}, inside data pages {in_pages:?}");
    // a page byte always carries data: every change there is refused
    assert_eq!(in_pages.intact, 0, "{in_pages:?}");
    assert!(anywhere.refused > 150 && in_pages.refused > 150);

    // the command line: one sentence naming the file and the column, exit 1; and training refuses it
    let mut rng = StdRng::seed_from_u64(7);
    let obs3 = &pages[4];
    let damaged = damage(
        &bytes,
        Damage::Flips,
        obs3.start + obs3.len() / 2..obs3.end,
        &mut rng,
    )
    .unwrap();
    std::fs::write(&bad, damaged).unwrap();
    let o = fbm(&["dataset", "verify", bad.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains(&bad.display().to_string())
            && err.contains("column `obs_3`")
            && err.contains("damaged"),
        "{err}"
    );
    let cfg = dir.join("c.toml");
    let text = tiny_config(&dir, 10, 0)
        .replace("cheetah", "walker")
        .replace("walker_run", "walker_stand")
        .replace(
            "collect = { agent = \"random\", episodes = 2, seed = 1 }",
            "",
        )
        .replace(
            &dir.join("data.parquet").display().to_string(),
            &bad.display().to_string(),
        );
    std::fs::write(&cfg, text).unwrap();
    let run = dir.join("run");
    let o = train_output(&cfg, &run, &[]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("column `obs_3`"));
    assert!(!run.exists(), "a run directory was left behind");
    let o = fbm(&["dataset", "verify", good.to_str().unwrap()]);
    ok(&o);
    assert!(String::from_utf8_lossy(&o.stdout).contains("every column chunk matches its checksum"));
}

/// `tests/fixtures/legacy_walker.parquet` holds 3 short synthetic walker episodes written by `store::save` as it
/// was at commit 1132c41, before checksums.
#[test]
fn datasets_written_before_checksums_load_and_can_be_repaired() {
    let dir = tmpdir("integrity-legacy");
    let legacy = dir.join("legacy.parquet");
    std::fs::copy(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/legacy_walker.parquet"),
        &legacy,
    )
    .unwrap();
    let (old, stats) = store::load_with_stats(&legacy).unwrap();
    assert!(!stats.checksums);
    assert_eq!((old.episodes(), old.transitions()), (3, 12));
    let o = fbm(&["dataset", "verify", legacy.to_str().unwrap()]);
    ok(&o);
    assert!(String::from_utf8_lossy(&o.stdout).contains("--repair-checksums"));
    let o = fbm(&[
        "dataset",
        "verify",
        legacy.to_str().unwrap(),
        "--repair-checksums",
    ]);
    ok(&o);
    let (new, stats) = store::load_with_stats(&legacy).unwrap();
    assert!(stats.checksums);
    assert_eq!(new, old);
    assert_eq!(
        store::add_checksums(&legacy).unwrap(),
        store::Repair::AlreadyVerified
    );
}

/// Every file of a checkpoint directory, by name.
fn files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| {
            let e = e.unwrap();
            (
                e.file_name().to_string_lossy().into_owned(),
                std::fs::read(e.path()).unwrap(),
            )
        })
        .collect();
    out.sort();
    out
}

#[test]
fn damaged_checkpoints_are_refused_and_resume_falls_back() {
    let dir = tmpdir("integrity-ckpt");
    let cfg = dir.join("c.toml");
    std::fs::write(&cfg, tiny_config(&dir, 30, 10)).unwrap();
    // a: 30 steps uninterrupted; b: 20 steps (checkpoints step_10, step_20, latest = 20)
    let (a, b) = (dir.join("a"), dir.join("b"));
    train(&cfg, &a, &[]);
    train(&cfg, &b, &["run.steps=20"]);
    let latest = b.join("checkpoints/latest");
    let original = files(&latest);
    let (state0, _) = checkpoint::read_state(&latest).unwrap();
    assert_eq!(state0.format, checkpoint::FORMAT);
    assert_eq!(state0.files.len(), original.len() - 1);
    let older = files(&b.join("checkpoints/step_10"));
    // a checkpoint written before manifests (format 1) still loads; a format-1 state holding a manifest is
    // damage
    let legacy = dir.join("legacy");
    copy_dir(&latest, &legacy);
    let state1 = checkpoint::CheckpointState {
        format: 1,
        files: Vec::new(),
        state_crc32: None,
        ..state0.clone()
    };
    std::fs::write(
        legacy.join("state.json"),
        serde_json::to_string(&state1).unwrap(),
    )
    .unwrap();
    assert_eq!(checkpoint::read_state(&legacy).unwrap().0, state1);
    let forged = checkpoint::CheckpointState {
        format: 1,
        ..state0.clone()
    };
    std::fs::write(
        legacy.join("state.json"),
        serde_json::to_string(&forged).unwrap(),
    )
    .unwrap();
    assert!(matches!(
        checkpoint::read_state(&legacy),
        Err(checkpoint::CheckpointError::Damaged { .. })
    ));

    let mut rng = StdRng::seed_from_u64(11);
    let mut tally = Tally::default();
    let trial_dir = dir.join("trial");
    for trial in 0..240 {
        let _ = std::fs::remove_dir_all(&trial_dir);
        copy_dir(&b, &trial_dir);
        let ckpt = trial_dir.join("checkpoints/latest");
        let (name, bytes) = &original[rng.random_range(0..original.len())];
        // a fifth of the cases: a file swapped for the same file of the older checkpoint
        let damaged = if trial % 5 == 4 && name.ends_with(".mpk") {
            let (_, other) = older.iter().find(|(n, _)| n == name).unwrap();
            Some(other.clone())
        } else {
            damage(bytes, KINDS[trial % KINDS.len()], 0..bytes.len(), &mut rng)
        };
        let Some(damaged) = damaged.filter(|d| d != bytes) else {
            tally.unchanged += 1;
            continue;
        };
        std::fs::write(ckpt.join(name), &damaged).unwrap();
        let read = std::panic::catch_unwind(|| checkpoint::read_state(&ckpt))
            .unwrap_or_else(|_| panic!("trial {trial}: reading the checkpoint panicked"));
        match read {
            Err(e) => {
                let msg = e.to_string();
                assert!(
                    msg.starts_with(&ckpt.display().to_string()),
                    "trial {trial}: {msg}"
                );
                tally.refused += 1;
                // a resume falls back to the newest intact checkpoint (step_20)
                let (chosen, _, _) = checkpoint::resolve_intact(&trial_dir).unwrap();
                assert_eq!(
                    chosen,
                    trial_dir.join("checkpoints/step_20"),
                    "trial {trial}"
                );
            }
            Ok((state, _)) => {
                // only a change that alters no value passes (e.g. whitespace in state.json)
                assert_eq!(state, state0, "trial {trial}: damaged {name} was accepted");
                assert!(
                    name == "state.json",
                    "trial {trial}: damaged {name} was accepted"
                );
                tally.intact += 1;
            }
        }
    }
    eprintln!("checkpoint corruptions: {tally:?}");
    assert!(tally.refused > 200, "{tally:?}");

    // fbm eval refuses a damaged checkpoint in one sentence
    let (name, bytes) = original.iter().find(|(n, _)| n == "model.mpk").unwrap();
    let mut damaged = bytes.clone();
    damaged[bytes.len() / 2] ^= 4;
    std::fs::write(latest.join(name), &damaged).unwrap();
    let o = fbm(&[
        "eval",
        "--checkpoint",
        b.to_str().unwrap(),
        "--episodes",
        "1",
        "--labels",
        "100",
    ]);
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("damaged checkpoint (model.mpk does not match its checksum)"),
        "{err}"
    );
    // a resume with latest and step_20 damaged resumes from step_10 and ends exactly as the uninterrupted run
    // (every logged loss and every evaluation return identical)
    let step20 = b.join("checkpoints/step_20/actor_optim.mpk");
    let mut bytes = std::fs::read(&step20).unwrap();
    bytes.truncate(bytes.len() - 3);
    std::fs::write(&step20, bytes).unwrap();
    let o = fbm(&[
        "train",
        "--resume",
        b.to_str().unwrap(),
        "--set",
        "run.steps=30",
    ]);
    ok(&o);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains(&format!("warning: {} is damaged", latest.display()))
            && err.contains(&format!(
                "resuming from {} (step 10)",
                b.join("checkpoints/step_10").display()
            )),
        "{err}"
    );
    assert_eq!(strip(&a.join("train.csv")), strip(&b.join("train.csv")));
    assert_eq!(
        std::fs::read_to_string(a.join("eval.csv")).unwrap(),
        std::fs::read_to_string(b.join("eval.csv")).unwrap()
    );
}
