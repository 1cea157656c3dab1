//! Import of ExORL's `buffer/` folders (`episode_{index:06d}_{length}.npz`, `np.savez_compressed`; environments §8.2)
//! into the native store.

use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};

use rayon::prelude::*;

use super::npy::{self, NpyArray, NpyData};
use super::{DataError, Dataset, DatasetMeta};
use crate::env::{Domain, Dynamics};

/// One decoded episode.
struct Episode {
    obs: Vec<f32>,
    actions: Vec<f32>,
    physics: Vec<f64>,
}

/// The episode files of an ExORL folder (`SRC` or `SRC/buffer`), sorted by episode index.
pub fn episode_files(src: &Path) -> Result<Vec<PathBuf>, DataError> {
    let dir = if src.join("buffer").is_dir() {
        src.join("buffer")
    } else {
        src.to_path_buf()
    };
    let entries = std::fs::read_dir(&dir).map_err(|e| DataError::io(&dir, e))?;
    let mut files = Vec::new();
    for entry in entries {
        let path = entry.map_err(|e| DataError::io(&dir, e))?.path();
        if path.extension().is_some_and(|x| x == "npz") {
            let stem = path.file_stem().unwrap().to_string_lossy().into_owned();
            // `episode_000123_1000` (ExORL) or `20220101T000000_123_1000` (URLB): index is the second field
            let parts: Vec<&str> = stem.split('_').collect();
            let index = parts
                .get(1)
                .and_then(|s| s.parse::<u64>().ok())
                .ok_or_else(|| {
                    DataError::invalid(
                        &path,
                        "an .npz whose name is not `episode_{index}_{length}.npz`",
                    )
                })?;
            files.push((index, path));
        }
    }
    if files.is_empty() {
        return Err(DataError::invalid(
            &dir,
            "no episode_*.npz files here: point at an ExORL dataset folder (it holds buffer/)",
        ));
    }
    files.sort();
    Ok(files.into_iter().map(|(_, p)| p).collect())
}

fn read_member(
    zip: &mut zip::ZipArchive<File>,
    key: &str,
    path: &Path,
) -> Result<NpyArray, DataError> {
    let mut f = zip
        .by_name(&format!("{key}.npy"))
        .map_err(|_| DataError::invalid(path, format!("no '{key}' array in this episode file (ExORL files hold observation, action, physics)")))?;
    let mut bytes = Vec::with_capacity(f.size() as usize);
    f.read_to_end(&mut bytes).map_err(|e| {
        DataError::invalid(
            path,
            format!("'{key}': cannot decompress ({e}); the file is corrupt"),
        )
    })?;
    npy::parse(&bytes).map_err(|m| DataError::invalid(path, format!("'{key}': {m}")))
}

fn read_episode(path: &Path, domain: Domain) -> Result<Episode, DataError> {
    let file = File::open(path).map_err(|e| DataError::io(path, e))?;
    let mut zip = zip::ZipArchive::new(file).map_err(|e| {
        DataError::invalid(
            path,
            format!("not a readable .npz ({e}); it is truncated or corrupt"),
        )
    })?;
    let obs = read_member(&mut zip, "observation", path)?;
    let act = read_member(&mut zip, "action", path)?;
    let phys = read_member(&mut zip, "physics", path)?;
    let rows = obs.shape.first().copied().unwrap_or(0);
    let check = |a: &NpyArray, key: &str, dim: usize| -> Result<(), DataError> {
        if a.shape != [rows, dim] {
            return Err(DataError::invalid(
                path,
                format!(
                    "'{key}' has shape {:?}, but {domain} needs ({rows}, {dim}): is this the right --domain?",
                    a.shape
                ),
            ));
        }
        Ok(())
    };
    check(&obs, "observation", domain.obs_dim())?;
    check(&act, "action", domain.act_dim())?;
    check(&phys, "physics", domain.state_dim())?;
    if rows < 2 {
        return Err(DataError::invalid(
            path,
            "an episode needs at least 2 rows (reset + one step)",
        ));
    }
    if let Some(len) = path
        .file_stem()
        .and_then(|s| s.to_str())
        .and_then(|s| s.rsplit('_').next())
        .and_then(|s| s.parse::<usize>().ok())
        && len + 1 != rows
    {
        return Err(DataError::invalid(
            path,
            format!(
                "the name says {len} steps but the arrays hold {rows} rows (expected {})",
                len + 1
            ),
        ));
    }
    let as_f32 = |a: NpyArray, key: &str| match a.data {
        NpyData::F32(v) => Ok(v),
        NpyData::F64(_) => Err(DataError::invalid(
            path,
            format!("'{key}' is float64; ExORL stores float32"),
        )),
    };
    let physics = match phys.data {
        NpyData::F64(v) => v,
        NpyData::F32(_) => {
            return Err(DataError::invalid(
                path,
                "'physics' is float32; ExORL stores float64",
            ));
        }
    };
    let ep = Episode {
        obs: as_f32(obs, "observation")?,
        actions: as_f32(act, "action")?,
        physics,
    };
    let finite32 = |v: &[f32]| v.iter().position(|x| !x.is_finite());
    if let Some(i) = finite32(&ep.obs) {
        return Err(DataError::invalid(
            path,
            format!("non-finite observation at row {}", i / domain.obs_dim()),
        ));
    }
    if let Some(i) = finite32(&ep.actions) {
        return Err(DataError::invalid(
            path,
            format!("non-finite action at row {}", i / domain.act_dim()),
        ));
    }
    if let Some(i) = ep.physics.iter().position(|x| !x.is_finite()) {
        return Err(DataError::invalid(
            path,
            format!("non-finite physics state at row {}", i / domain.state_dim()),
        ));
    }
    Ok(ep)
}

/// Reads every episode of an ExORL folder in parallel (order kept), checking each against `domain`.
/// `on_file` is called after each file (for a progress bar).
pub fn import(
    src: &Path,
    domain: Domain,
    max_episodes: Option<usize>,
    on_file: &(dyn Fn() + Sync),
) -> Result<Dataset, DataError> {
    let mut files = episode_files(src)?;
    if let Some(n) = max_episodes {
        files.truncate(n);
    }
    import_files(src, &files, domain, on_file)
}

/// [`import`] of episode files already listed by [`episode_files`] (so that a caller can size a progress bar
/// without listing the folder twice).
pub fn import_files(
    src: &Path,
    files: &[PathBuf],
    domain: Domain,
    on_file: &(dyn Fn() + Sync),
) -> Result<Dataset, DataError> {
    // read in parallel, then the first failure in file order (rayon's own Result collect reports whichever
    // failure a thread met first, so the error would depend on timing)
    let read: Vec<Result<Episode, DataError>> = files
        .par_iter()
        .map(|p| {
            let e = read_episode(p, domain);
            on_file();
            e
        })
        .collect();
    let episodes: Vec<Episode> = read.into_iter().collect::<Result<_, _>>()?;
    let meta = DatasetMeta::new(
        domain,
        format!("exorl:{}", src.display()),
        None,
        Dynamics::default(),
        "unknown (ExORL)",
    );
    let mut ds = Dataset::new(meta);
    let rows: usize = episodes
        .iter()
        .map(|e| e.obs.len() / domain.obs_dim())
        .sum();
    ds.obs.reserve_exact(rows * domain.obs_dim());
    ds.actions.reserve_exact(rows * domain.act_dim());
    ds.physics.reserve_exact(rows * domain.state_dim());
    for e in episodes {
        ds.push_episode(&e.obs, &e.actions, &e.physics);
    }
    Ok(ds)
}

/// Writes one episode as an ExORL `.npz` (`np.savez_compressed` layout, with zero rewards and unit discounts).
/// Used by tests and by tools that hand data back to the Python references.
pub fn write_episode_npz(
    path: &Path,
    obs: &NpyArray,
    action: &NpyArray,
    physics: &NpyArray,
) -> std::io::Result<()> {
    use std::io::Write;
    let rows = obs.shape[0];
    let file = File::create(path)?;
    let mut zip = zip::ZipWriter::new(file);
    let opts = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Deflated);
    let ones = NpyArray {
        shape: vec![rows, 1],
        data: NpyData::F32(vec![1.0; rows]),
    };
    let zeros = NpyArray {
        shape: vec![rows, 1],
        data: NpyData::F32(vec![0.0; rows]),
    };
    for (key, a) in [
        ("observation", obs),
        ("action", action),
        ("reward", &zeros),
        ("discount", &ones),
        ("physics", physics),
    ] {
        zip.start_file(format!("{key}.npy"), opts)
            .map_err(std::io::Error::other)?;
        zip.write_all(&npy::encode(a))?;
    }
    zip.finish().map_err(std::io::Error::other)?;
    Ok(())
}
