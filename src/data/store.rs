//! The native dataset store: one Parquet file, one row per stored timestep.
//!
//! Columns: `episode` (INT32, 0-based and contiguous), `obs_0 … obs_{D-1}` (FLOAT), `act_0 … act_{A-1}` (FLOAT),
//! `phys_0 … phys_{P-1}` (DOUBLE), all required. The file's key-value metadata holds `fbm.format` (the format
//! version), `fbm.meta` (the [`DatasetMeta`] as JSON) and `fbm.checksums` (a CRC32 of every column chunk's
//! values and of `fbm.meta`). Loading reads column chunks into exact-size contiguous arrays, so memory use is
//! the raw bytes of the arrays plus one column chunk.
//!
//! Integrity: Parquet's own page CRCs are optional and the `parquet` crate does not write them, so the store
//! keeps its own checksums in the footer and every load verifies each column chunk as it is decoded. A file
//! written before checksums existed still loads, with a notice; `fbm dataset verify --repair-checksums`
//! ([`add_checksums`]) adds them.

use std::fs::File;
use std::path::Path;
use std::sync::Arc;

use parquet::basic::{Compression, Type as PhysicalType};
use parquet::column::reader::ColumnReader;
use parquet::data_type::{DataType, DoubleType, FloatType, Int32Type};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::{EnabledStatistics, WriterProperties};
use parquet::file::reader::{FileReader, SerializedFileReader};
use parquet::file::writer::SerializedFileWriter;
use parquet::schema::parser::parse_message_type;
use serde::{Deserialize, Serialize};

use super::{DataError, Dataset, DatasetMeta, write_atomically};

/// Version of the on-disk layout; bumped when it changes.
pub const FORMAT_VERSION: &str = "1";
const META_KEY: &str = "fbm.meta";
const FORMAT_KEY: &str = "fbm.format";
const CHECKSUM_KEY: &str = "fbm.checksums";
/// What [`Checksums`] hash: CRC32 (IEEE) of each column chunk's values as little-endian bytes.
const CHECKSUM_ALGORITHM: &str = "crc32-le-values";
/// Rows per row group when writing.
const ROW_GROUP_ROWS: usize = 100_100;

/// The footer's `fbm.checksums` (JSON): one CRC32 per column chunk, over the values, and one of `fbm.meta`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
struct Checksums {
    algorithm: String,
    /// CRC32 of the `fbm.meta` JSON text.
    meta: u32,
    /// `[row group][column]`, columns in schema order.
    columns: Vec<Vec<u32>>,
}

/// The column value types, whose in-memory bytes are their little-endian encoding (no padding).
trait Plain: Copy {}
impl Plain for i32 {}
impl Plain for f32 {}
impl Plain for f64 {}

#[cfg(not(target_endian = "little"))]
compile_error!("the dataset checksums hash values as little-endian bytes");

fn crc_of<T: Plain>(values: &[T]) -> u32 {
    // SAFETY: i32, f32 and f64 are plain old data without padding; the slice covers exactly their bytes.
    let bytes = unsafe {
        std::slice::from_raw_parts(values.as_ptr().cast::<u8>(), std::mem::size_of_val(values))
    };
    crc32fast::hash(bytes)
}

/// The error for a file whose bytes are not what was written: `what` went wrong, and how to recover.
fn damaged(path: &Path, what: &str) -> DataError {
    DataError::invalid(
        path,
        format!(
            "{what}: the file is damaged; restore it from a copy or re-create it with `fbm collect` or `fbm dataset import-exorl`"
        ),
    )
}

/// Bytes of one row's observation, action and physics values once loaded.
fn row_bytes(meta: &DatasetMeta) -> usize {
    4 * meta.obs_dim + 4 * meta.act_dim + 8 * meta.physics_dim
}

fn column_names(meta: &DatasetMeta) -> Vec<String> {
    let mut names = vec!["episode".to_string()];
    names.extend((0..meta.obs_dim).map(|i| format!("obs_{i}")));
    names.extend((0..meta.act_dim).map(|i| format!("act_{i}")));
    names.extend((0..meta.physics_dim).map(|i| format!("phys_{i}")));
    names
}

fn schema(meta: &DatasetMeta) -> String {
    let mut s = String::from("message fbm_dataset {\n");
    for (c, name) in column_names(meta).iter().enumerate() {
        let t = if c == 0 {
            "int32"
        } else if c <= meta.obs_dim + meta.act_dim {
            "float"
        } else {
            "double"
        };
        s += &format!("  required {t} {name};\n");
    }
    s + "}\n"
}

/// Writes `ds` to `path` (atomically: a temporary sibling renamed at the end).
pub fn save(ds: &Dataset, path: &Path) -> Result<(), DataError> {
    let meta = &ds.meta;
    let pq = |e: parquet::errors::ParquetError| {
        DataError::invalid(path, format!("cannot write Parquet: {e}"))
    };
    let schema = Arc::new(parse_message_type(&schema(meta)).map_err(pq)?);
    let meta_json = serde_json::to_string(meta).expect("metadata serialises");
    let props = Arc::new(
        WriterProperties::builder()
            .set_compression(Compression::SNAPPY)
            .set_dictionary_enabled(false)
            .set_statistics_enabled(EnabledStatistics::None)
            .set_key_value_metadata(Some(vec![
                KeyValue::new(FORMAT_KEY.to_string(), FORMAT_VERSION.to_string()),
                KeyValue::new(META_KEY.to_string(), meta_json.clone()),
            ]))
            .build(),
    );
    // per-row episode ids
    let mut episode_of_row = Vec::with_capacity(ds.rows());
    for e in 0..ds.episodes() {
        episode_of_row.extend(std::iter::repeat_n(e as i32, ds.episode(e).len()));
    }
    write_atomically(path, |tmp| {
        let file = File::create(tmp).map_err(|e| DataError::io(tmp, e))?;
        let mut w = SerializedFileWriter::new(file, schema, props).map_err(pq)?;
        let rows = ds.rows();
        let mut buf32 = Vec::new();
        let mut buf64 = Vec::new();
        let mut sums = Checksums {
            algorithm: CHECKSUM_ALGORITHM.into(),
            meta: crc32fast::hash(meta_json.as_bytes()),
            columns: Vec::new(),
        };
        for start in (0..rows).step_by(ROW_GROUP_ROWS) {
            let end = (start + ROW_GROUP_ROWS).min(rows);
            let mut rg = w.next_row_group().map_err(pq)?;
            let mut group_sums = Vec::new();
            let mut c = 0usize;
            while let Some(mut col) = rg.next_column().map_err(pq)? {
                let (obs, act) = (meta.obs_dim, meta.act_dim);
                if c == 0 {
                    group_sums.push(crc_of(&episode_of_row[start..end]));
                    col.typed::<Int32Type>()
                        .write_batch(&episode_of_row[start..end], None, None)
                        .map_err(pq)?;
                } else if c <= obs + act {
                    let (arr, dim, k) = if c <= obs {
                        (&ds.obs, obs, c - 1)
                    } else {
                        (&ds.actions, act, c - 1 - obs)
                    };
                    buf32.clear();
                    buf32.extend((start..end).map(|r| arr[r * dim + k]));
                    group_sums.push(crc_of(&buf32));
                    col.typed::<FloatType>()
                        .write_batch(&buf32, None, None)
                        .map_err(pq)?;
                } else {
                    let (dim, k) = (meta.physics_dim, c - 1 - obs - act);
                    buf64.clear();
                    buf64.extend((start..end).map(|r| ds.physics[r * dim + k]));
                    group_sums.push(crc_of(&buf64));
                    col.typed::<DoubleType>()
                        .write_batch(&buf64, None, None)
                        .map_err(pq)?;
                }
                col.close().map_err(pq)?;
                c += 1;
            }
            rg.close().map_err(pq)?;
            sums.columns.push(group_sums);
        }
        w.append_key_value_metadata(KeyValue::new(
            CHECKSUM_KEY.to_string(),
            serde_json::to_string(&sums).expect("checksums serialise"),
        ));
        w.close().map_err(pq)?;
        Ok(())
    })
}

/// What `fbm dataset info` shows, read from the metadata and the episode column only.
#[derive(Clone, Debug, serde::Serialize)]
pub struct DatasetInfo {
    pub path: String,
    pub meta: DatasetMeta,
    pub episodes: usize,
    pub transitions: usize,
    pub rows: usize,
    pub file_bytes: u64,
    /// Bytes of the arrays once loaded.
    pub array_bytes: usize,
    /// Whether the file carries fbm's column checksums (files written before them do not).
    pub checksums: bool,
}

pub fn info(path: &Path) -> Result<DatasetInfo, DataError> {
    let reader = open(path)?;
    let (meta, mut verifier) = read_footer(&reader, path)?;
    let md = reader.metadata();
    let rows = md.file_metadata().num_rows() as usize;
    let corrupt =
        |e: parquet::errors::ParquetError| DataError::invalid(path, format!("corrupt data ({e})"));
    let mut ids = Vec::with_capacity(rows);
    for g in 0..md.num_row_groups() {
        let col = reader
            .get_row_group(g)
            .map_err(corrupt)?
            .get_column_reader(0)
            .map_err(corrupt)?;
        let before = ids.len();
        read_column::<Int32Type>(col, md.row_group(g).num_rows() as usize, &mut ids)
            .map_err(corrupt)?;
        verifier.check(g, 0, &ids[before..])?;
    }
    let episodes = ids.last().map_or(0, |&e| e as usize + 1);
    let file_bytes = std::fs::metadata(path)
        .map_err(|e| DataError::io(path, e))?
        .len();
    let array_bytes = rows * row_bytes(&meta);
    Ok(DatasetInfo {
        path: path.display().to_string(),
        meta,
        episodes,
        transitions: rows.saturating_sub(episodes),
        rows,
        file_bytes,
        array_bytes,
        checksums: verifier.sums.is_some(),
    })
}

fn open(path: &Path) -> Result<SerializedFileReader<File>, DataError> {
    if path.is_dir() {
        return Err(DataError::invalid(
            path,
            "is a folder, not a dataset file (an ExORL buffer folder needs `fbm dataset import-exorl` first)",
        ));
    }
    let file = File::open(path).map_err(|e| DataError::io(path, e))?;
    SerializedFileReader::new(file).map_err(|e| {
        DataError::invalid(path, format!("not a readable Parquet file ({e}); it is truncated or corrupt: re-create it with `fbm collect` or `fbm dataset import-exorl`"))
    })
}

/// Checks the column chunks of one file against its footer's checksums as they are decoded.
struct Verifier<'a> {
    path: &'a Path,
    /// `None` for a file written before checksums existed.
    sums: Option<Checksums>,
    names: Vec<String>,
    /// Time spent hashing, for `fbm bench data`.
    seconds: f64,
}

impl Verifier<'_> {
    fn check<T: Plain>(
        &mut self,
        group: usize,
        column: usize,
        values: &[T],
    ) -> Result<(), DataError> {
        let Some(sums) = &self.sums else {
            return Ok(());
        };
        let t = std::time::Instant::now();
        let crc = crc_of(values);
        self.seconds += t.elapsed().as_secs_f64();
        if crc != sums.columns[group][column] {
            return Err(damaged(
                self.path,
                &format!(
                    "column `{}` (row group {} of {}) does not match its checksum",
                    self.names[column],
                    group + 1,
                    sums.columns.len()
                ),
            ));
        }
        Ok(())
    }
}

/// Reads and checks the footer: format, metadata, schema (names and types) and the checksums' shape.
fn read_footer<'a>(
    reader: &SerializedFileReader<File>,
    path: &'a Path,
) -> Result<(DatasetMeta, Verifier<'a>), DataError> {
    let md = reader.metadata();
    let kv = md
        .file_metadata()
        .key_value_metadata()
        .cloned()
        .unwrap_or_default();
    let get = |k: &str| kv.iter().find(|x| x.key == k).and_then(|x| x.value.clone());
    let format = get(FORMAT_KEY).ok_or_else(|| {
        DataError::invalid(
            path,
            "a Parquet file but not an fbm dataset (no fbm.format metadata)",
        )
    })?;
    if format != FORMAT_VERSION {
        return Err(DataError::invalid(
            path,
            format!("dataset format {format}, but this fbm reads format {FORMAT_VERSION}"),
        ));
    }
    let json = get(META_KEY).ok_or_else(|| DataError::invalid(path, "no fbm.meta metadata"))?;
    let sums = match get(CHECKSUM_KEY) {
        None => None,
        Some(text) => {
            let sums: Checksums = serde_json::from_str(&text).map_err(|e| {
                damaged(
                    path,
                    &format!("its fbm.checksums metadata is unreadable ({e})"),
                )
            })?;
            if sums.algorithm != CHECKSUM_ALGORITHM {
                return Err(DataError::invalid(
                    path,
                    format!(
                        "checksums of kind `{}`, but this fbm knows `{CHECKSUM_ALGORITHM}`",
                        sums.algorithm
                    ),
                ));
            }
            if sums.meta != crc32fast::hash(json.as_bytes()) {
                return Err(damaged(
                    path,
                    "its fbm.meta metadata does not match its checksum",
                ));
            }
            Some(sums)
        }
    };
    let meta: DatasetMeta = serde_json::from_str(&json)
        .map_err(|e| DataError::invalid(path, format!("bad fbm.meta metadata: {e}")))?;
    let names = column_names(&meta);
    let cols = md.file_metadata().schema_descr().columns();
    if cols.len() != names.len() {
        return Err(DataError::invalid(
            path,
            format!(
                "{} columns, but its metadata implies {}",
                cols.len(),
                names.len()
            ),
        ));
    }
    for (c, col) in cols.iter().enumerate() {
        let t = col.physical_type();
        let want = if c == 0 {
            PhysicalType::INT32
        } else if c <= meta.obs_dim + meta.act_dim {
            PhysicalType::FLOAT
        } else {
            PhysicalType::DOUBLE
        };
        if t != want {
            return Err(DataError::invalid(
                path,
                format!("column {} has type {t:?}", col.name()),
            ));
        }
        if col.name() != names[c] {
            return Err(damaged(
                path,
                &format!(
                    "column {c} is named `{}` instead of `{}`",
                    col.name(),
                    names[c]
                ),
            ));
        }
    }
    if let Some(sums) = &sums
        && (sums.columns.len() != md.num_row_groups()
            || sums.columns.iter().any(|g| g.len() != names.len()))
    {
        return Err(damaged(
            path,
            "its checksums do not cover its row groups and columns",
        ));
    }
    // a row count the file cannot hold (Snappy expands at most ~21×) is damage, refused before any allocation
    let rows = md.file_metadata().num_rows() as usize;
    let file_bytes = std::fs::metadata(path)
        .map_err(|e| DataError::io(path, e))?
        .len() as usize;
    if rows
        .checked_mul(row_bytes(&meta))
        .is_none_or(|b| b > file_bytes.saturating_mul(32).max(1 << 20))
    {
        return Err(damaged(
            path,
            &format!("its footer claims {rows} rows, more than the file can hold"),
        ));
    }
    let verifier = Verifier {
        path,
        sums,
        names,
        seconds: 0.0,
    };
    Ok((meta, verifier))
}

/// How a load went: whether the file was verified, and the time spent hashing.
#[derive(Clone, Copy, Debug)]
pub struct LoadStats {
    pub checksums: bool,
    pub verify_s: f64,
}

/// Loads a dataset written by [`save`], verifying its checksums and checking schema, episode index,
/// dimensions and finiteness. A file without checksums (written before they existed) loads with a notice.
pub fn load(path: &Path) -> Result<Dataset, DataError> {
    let (ds, stats) = load_with_stats(path)?;
    if !stats.checksums {
        eprintln!(
            "note: {} has no checksums (written before fbm stored them), so damage to it cannot be detected; add them with `fbm dataset verify {} --repair-checksums`",
            path.display(),
            path.display()
        );
    }
    Ok(ds)
}

/// [`load`] without the notice, with what the verification found and cost.
pub fn load_with_stats(path: &Path) -> Result<(Dataset, LoadStats), DataError> {
    let reader = open(path)?;
    let (meta, mut verifier) = read_footer(&reader, path)?;
    let md = reader.metadata();
    let rows = md.file_metadata().num_rows() as usize;
    let want = 1 + meta.obs_dim + meta.act_dim + meta.physics_dim;
    let mut ds = Dataset::new(meta.clone());
    ds.obs = vec![0.0; rows * meta.obs_dim];
    ds.actions = vec![0.0; rows * meta.act_dim];
    ds.physics = vec![0.0; rows * meta.physics_dim];
    let mut episode_ids: Vec<i32> = Vec::with_capacity(rows);
    let corrupt = |e: parquet::errors::ParquetError| {
        DataError::invalid(
            path,
            format!(
                "corrupt data ({e}): re-create the file with `fbm collect` or `fbm dataset import-exorl`"
            ),
        )
    };
    let mut offset = 0usize;
    let (mut b32, mut b64) = (Vec::<f32>::new(), Vec::<f64>::new());
    for g in 0..md.num_row_groups() {
        let rg = reader.get_row_group(g).map_err(corrupt)?;
        let n = md.row_group(g).num_rows() as usize;
        if offset + n > rows {
            return Err(DataError::invalid(
                path,
                "row groups hold more rows than the footer says",
            ));
        }
        for c in 0..want {
            let col = rg.get_column_reader(c).map_err(corrupt)?;
            if c == 0 {
                let before = episode_ids.len();
                read_column::<Int32Type>(col, n, &mut episode_ids).map_err(corrupt)?;
                check_count(path, episode_ids.len() - before, n)?;
                verifier.check(g, c, &episode_ids[before..])?;
            } else if c <= meta.obs_dim + meta.act_dim {
                b32.clear();
                read_column::<FloatType>(col, n, &mut b32).map_err(corrupt)?;
                check_count(path, b32.len(), n)?;
                verifier.check(g, c, &b32)?;
                let (arr, dim, k) = if c <= meta.obs_dim {
                    (&mut ds.obs, meta.obs_dim, c - 1)
                } else {
                    (&mut ds.actions, meta.act_dim, c - 1 - meta.obs_dim)
                };
                for (i, v) in b32.iter().enumerate() {
                    arr[(offset + i) * dim + k] = *v;
                }
            } else {
                b64.clear();
                read_column::<DoubleType>(col, n, &mut b64).map_err(corrupt)?;
                check_count(path, b64.len(), n)?;
                verifier.check(g, c, &b64)?;
                let (dim, k) = (meta.physics_dim, c - 1 - meta.obs_dim - meta.act_dim);
                for (i, v) in b64.iter().enumerate() {
                    ds.physics[(offset + i) * dim + k] = *v;
                }
            }
        }
        offset += n;
    }
    if offset != rows {
        return Err(DataError::invalid(
            path,
            format!("{offset} rows read, but the footer says {rows}"),
        ));
    }
    // episode index: ids 0, 1, 2, ... in contiguous runs
    ds.episode_starts = vec![0];
    for r in 1..rows {
        let (a, b) = (episode_ids[r - 1], episode_ids[r]);
        if b == a + 1 {
            ds.episode_starts.push(r);
        } else if b != a {
            return Err(DataError::invalid(
                path,
                format!("episode column jumps from {a} to {b} at row {r}"),
            ));
        }
    }
    if rows > 0 {
        if episode_ids[0] != 0 {
            return Err(DataError::invalid(path, "episode ids must start at 0"));
        }
        ds.episode_starts.push(rows);
    }
    if let Some(e) = (0..ds.episodes()).find(|&e| ds.episode(e).len() < 2) {
        return Err(DataError::invalid(
            path,
            format!("episode {e} has no transition"),
        ));
    }
    ds.validate(path)?;
    let stats = LoadStats {
        checksums: verifier.sums.is_some(),
        verify_s: verifier.seconds,
    };
    Ok((ds, stats))
}

/// What [`add_checksums`] did.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Repair {
    /// The file had checksums already, and they verified.
    AlreadyVerified,
    /// The file had none; it was rewritten (atomically) with them, and the rewrite reads back identical.
    Added,
}

/// Adds checksums to a file written before they existed, in place: the file is loaded (every other check
/// applies) and handed to [`rewrite_with_checksums`].
pub fn add_checksums(path: &Path) -> Result<Repair, DataError> {
    let (ds, stats) = load_with_stats(path)?;
    if stats.checksums {
        return Ok(Repair::AlreadyVerified);
    }
    rewrite_with_checksums(&ds, path)?;
    Ok(Repair::Added)
}

/// Rewrites `path`, already loaded as `ds`, atomically by [`save`] (so with checksums) and reads it back.
/// Checksums cannot vouch for damage done before they were added.
pub fn rewrite_with_checksums(ds: &Dataset, path: &Path) -> Result<(), DataError> {
    save(ds, path)?;
    let (back, stats) = load_with_stats(path)?;
    if !stats.checksums || back != *ds {
        return Err(DataError::invalid(
            path,
            "the rewritten file does not read back as it was written",
        ));
    }
    Ok(())
}

fn check_count(path: &Path, got: usize, want: usize) -> Result<(), DataError> {
    if got != want {
        return Err(DataError::invalid(
            path,
            format!("a column chunk holds {got} values instead of {want}: the file is corrupt"),
        ));
    }
    Ok(())
}

fn read_column<T: DataType>(
    col: ColumnReader,
    n: usize,
    out: &mut Vec<T::T>,
) -> parquet::errors::Result<()>
where
    T::T: Clone,
{
    let mut r = T::get_column_reader(col)
        .ok_or_else(|| parquet::errors::ParquetError::General("column type mismatch".into()))?;
    let mut left = n;
    while left > 0 {
        let (records, _, _) = r.read_records(left, None, None, out)?;
        if records == 0 {
            break;
        }
        left -= records;
    }
    Ok(())
}
