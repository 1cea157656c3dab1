//! The native dataset store: one Parquet file, one row per stored timestep.
//!
//! Columns: `episode` (INT32, 0-based and contiguous), `obs_0 … obs_{D-1}` (FLOAT), `act_0 … act_{A-1}` (FLOAT),
//! `phys_0 … phys_{P-1}` (DOUBLE), all required. The file's key-value metadata holds `fbm.format` (the format
//! version) and `fbm.meta` (the [`DatasetMeta`] as JSON). Loading reads column chunks into exact-size
//! contiguous arrays, so memory use is the raw bytes of the arrays plus one column chunk.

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

use super::{DataError, Dataset, DatasetMeta, write_atomically};

/// Version of the on-disk layout; bumped when it changes.
pub const FORMAT_VERSION: &str = "1";
const META_KEY: &str = "fbm.meta";
const FORMAT_KEY: &str = "fbm.format";
/// Rows per row group when writing.
const ROW_GROUP_ROWS: usize = 100_100;

fn schema(meta: &DatasetMeta) -> String {
    let mut s = String::from("message fbm_dataset {\n  required int32 episode;\n");
    for i in 0..meta.obs_dim {
        s += &format!("  required float obs_{i};\n");
    }
    for i in 0..meta.act_dim {
        s += &format!("  required float act_{i};\n");
    }
    for i in 0..meta.physics_dim {
        s += &format!("  required double phys_{i};\n");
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
                KeyValue::new(META_KEY.to_string(), meta_json),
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
        for start in (0..rows).step_by(ROW_GROUP_ROWS) {
            let end = (start + ROW_GROUP_ROWS).min(rows);
            let mut rg = w.next_row_group().map_err(pq)?;
            let mut c = 0usize;
            while let Some(mut col) = rg.next_column().map_err(pq)? {
                let (obs, act) = (meta.obs_dim, meta.act_dim);
                if c == 0 {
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
                    col.typed::<FloatType>()
                        .write_batch(&buf32, None, None)
                        .map_err(pq)?;
                } else {
                    let (dim, k) = (meta.physics_dim, c - 1 - obs - act);
                    buf64.clear();
                    buf64.extend((start..end).map(|r| ds.physics[r * dim + k]));
                    col.typed::<DoubleType>()
                        .write_batch(&buf64, None, None)
                        .map_err(pq)?;
                }
                col.close().map_err(pq)?;
                c += 1;
            }
            rg.close().map_err(pq)?;
        }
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
}

pub fn info(path: &Path) -> Result<DatasetInfo, DataError> {
    let reader = open(path)?;
    let meta = parse_meta(&reader, path)?;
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
        read_column::<Int32Type>(col, md.row_group(g).num_rows() as usize, &mut ids)
            .map_err(corrupt)?;
    }
    let episodes = ids.last().map_or(0, |&e| e as usize + 1);
    let file_bytes = std::fs::metadata(path)
        .map_err(|e| DataError::io(path, e))?
        .len();
    let array_bytes = rows * (4 * meta.obs_dim + 4 * meta.act_dim + 8 * meta.physics_dim);
    Ok(DatasetInfo {
        path: path.display().to_string(),
        meta,
        episodes,
        transitions: rows - episodes,
        rows,
        file_bytes,
        array_bytes,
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

fn parse_meta(reader: &SerializedFileReader<File>, path: &Path) -> Result<DatasetMeta, DataError> {
    let kv = reader
        .metadata()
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
    serde_json::from_str(&json)
        .map_err(|e| DataError::invalid(path, format!("bad fbm.meta metadata: {e}")))
}

/// Loads a dataset written by [`save`], checking schema, episode index, dimensions and finiteness.
pub fn load(path: &Path) -> Result<Dataset, DataError> {
    let reader = open(path)?;
    let meta = parse_meta(&reader, path)?;
    let md = reader.metadata();
    let rows = md.file_metadata().num_rows() as usize;
    let cols = md.file_metadata().schema_descr().columns();
    let want = 1 + meta.obs_dim + meta.act_dim + meta.physics_dim;
    if cols.len() != want {
        return Err(DataError::invalid(
            path,
            format!("{} columns, but its metadata implies {want}", cols.len()),
        ));
    }
    for (c, col) in cols.iter().enumerate() {
        let t = col.physical_type();
        let ok = if c == 0 {
            t == PhysicalType::INT32
        } else if c <= meta.obs_dim + meta.act_dim {
            t == PhysicalType::FLOAT
        } else {
            t == PhysicalType::DOUBLE
        };
        if !ok {
            return Err(DataError::invalid(
                path,
                format!("column {} has type {t:?}", col.name()),
            ));
        }
    }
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
            } else if c <= meta.obs_dim + meta.act_dim {
                b32.clear();
                read_column::<FloatType>(col, n, &mut b32).map_err(corrupt)?;
                check_count(path, b32.len(), n)?;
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
    Ok(ds)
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
