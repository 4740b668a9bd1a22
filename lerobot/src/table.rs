//! Parquet tables as the importer needs them: a streaming reader over chosen columns, and
//! columns as plain values (any numeric type pandas or pyarrow writes, lists or fixed-size
//! lists, image structs), each failure naming the column.

use std::fs::File;
use std::path::{Path, PathBuf};

use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, Int64Type};
use arrow_array::{Array, ArrayRef, RecordBatch};
use arrow_schema::DataType;
use parquet::arrow::ProjectionMask;
use parquet::arrow::arrow_reader::{ArrowReaderOptions, ParquetRecordBatchReader, ParquetRecordBatchReaderBuilder};

use crate::{Result, bad};

/// Rows per batch: bounded memory whatever the file's size (a batch of image features
/// holds this many PNGs).
pub(crate) const BATCH_ROWS: usize = 64;

/// A Parquet file read batch by batch.
pub(crate) struct Table {
    pub path: PathBuf,
    reader: ParquetRecordBatchReader,
}

impl std::fmt::Debug for Table {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Table").field("path", &self.path).finish()
    }
}

impl Table {
    /// Opens `path`, reading only the top-level `columns` that exist (all when None).
    pub fn open(path: &Path, columns: Option<&[&str]>) -> Result<Self> {
        let file = File::open(path).map_err(|e| bad(path, e))?;
        // The Arrow schema pyarrow embeds (an IPC flatbuffer in the footer's metadata) is not
        // read: arrow-ipc 58 panics on some malformed ones (found by fuzzing), and the
        // Parquet schema alone gives every type the importer reads (lists may come back as
        // plain lists instead of fixed-size ones; the readers take both).
        let options = ArrowReaderOptions::new().with_skip_arrow_metadata(true);
        let builder = contain_panics(path, || ParquetRecordBatchReaderBuilder::try_new_with_options(file, options))?
            .map_err(|e| bad(path, format!("not a readable Parquet file: {e}")))?;
        let len = std::fs::metadata(path).map_err(|e| bad(path, e))?.len();
        check_chunks(builder.metadata(), len, path)?;
        let builder = match columns {
            None => builder,
            Some(names) => {
                let roots: Vec<usize> = builder
                    .schema()
                    .fields()
                    .iter()
                    .enumerate()
                    .filter(|(_, f)| names.contains(&f.name().as_str()))
                    .map(|(i, _)| i)
                    .collect();
                let mask = ProjectionMask::roots(builder.parquet_schema(), roots);
                builder.with_projection(mask)
            }
        };
        let reader = contain_panics(path, || builder.with_batch_size(BATCH_ROWS).build())?
            .map_err(|e| bad(path, format!("reading Parquet: {e}")))?;
        Ok(Self { path: path.to_path_buf(), reader })
    }

    /// The next batch of rows, or None at the end.
    pub fn next_batch(&mut self) -> Result<Option<RecordBatch>> {
        let reader = &mut self.reader;
        match contain_panics(&self.path, || reader.next())? {
            None => Ok(None),
            Some(Ok(b)) => Ok(Some(b)),
            Some(Err(e)) => Err(bad(&self.path, format!("reading Parquet: {e}"))),
        }
    }

    /// All rows (for small metadata tables).
    pub fn read_all(path: &Path, columns: Option<&[&str]>) -> Result<Vec<RecordBatch>> {
        let mut t = Self::open(path, columns)?;
        let mut out = Vec::new();
        while let Some(b) = t.next_batch()? {
            out.push(b);
        }
        Ok(out)
    }
}

thread_local! {
    /// Set while the parquet crate decodes: a panic there is turned into an error.
    static DECODING: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Runs `f` (parquet's decoding), turning a panic inside it into an error naming the file.
/// The parquet crate asserts on some malformed pages instead of returning an error (a
/// dictionary-encoded page without its dictionary, found by fuzzing); those assertions
/// are its bugs, but a user's corrupted file must still get a message, not a crash. While
/// `f` runs, the panic hook stays quiet on this thread (the error says what happened).
fn contain_panics<T>(path: &Path, f: impl FnOnce() -> T) -> Result<T> {
    static HOOK: std::sync::Once = std::sync::Once::new();
    HOOK.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if !DECODING.with(std::cell::Cell::get) {
                previous(info);
            }
        }));
    });
    DECODING.with(|d| d.set(true));
    let out = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f));
    DECODING.with(|d| d.set(false));
    out.map_err(|p| {
        let what = p
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| p.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "an internal assertion".into());
        bad(path, format!("malformed Parquet data (the reader stopped at: {what})"))
    })
}

/// Every column chunk's byte range inside the file: the parquet crate asserts on
/// negative offsets rather than returning an error (found by fuzzing).
fn check_chunks(meta: &parquet::file::metadata::ParquetMetaData, len: u64, path: &Path) -> Result<()> {
    for (g, group) in meta.row_groups().iter().enumerate() {
        if group.num_rows() < 0 {
            return Err(bad(path, format!("row group {g} claims {} rows", group.num_rows())));
        }
        for (c, col) in group.columns().iter().enumerate() {
            let start = col.dictionary_page_offset().unwrap_or(col.data_page_offset());
            let size = col.compressed_size();
            if start < 0 || size < 0 || (start as u64).saturating_add(size as u64) > len {
                return Err(bad(
                    path,
                    format!(
                        "row group {g} column {c}: a chunk at byte {start} of {size} bytes in a file of {len} bytes"
                    ),
                ));
            }
        }
    }
    Ok(())
}

/// A column of a batch, by name.
pub(crate) fn column<'a>(batch: &'a RecordBatch, name: &str, path: &Path) -> Result<&'a ArrayRef> {
    batch.column_by_name(name).ok_or_else(|| bad(path, format!("no column `{name}`")))
}

fn no_nulls(col: &dyn Array, name: &str, path: &Path) -> Result<()> {
    if col.null_count() > 0 {
        return Err(bad(path, format!("column `{name}` has {} missing values", col.null_count())));
    }
    Ok(())
}

fn cast(col: &dyn Array, to: &DataType, name: &str, path: &Path) -> Result<ArrayRef> {
    let col = arrow_array::make_array(col.to_data());
    arrow_cast::cast(&col, to).map_err(|e| bad(path, format!("column `{name}` ({}) as {to}: {e}", col.data_type())))
}

/// A numeric column (or a column of one-element lists) cast to the primitive type `T`.
fn numbers<T: arrow_array::ArrowPrimitiveType>(col: &dyn Array, name: &str, path: &Path) -> Result<Vec<T::Native>> {
    let col = scalars(col, name, path)?;
    if !col.data_type().is_numeric() {
        return Err(bad(path, format!("column `{name}` holds {}, not numbers", col.data_type())));
    }
    let v = cast(&col, &T::DATA_TYPE, name, path)?;
    no_nulls(&v, name, path)?;
    Ok(v.as_primitive::<T>().values().to_vec())
}

/// A numeric column (or a column of one-element lists) as i64 values.
pub(crate) fn i64s(col: &dyn Array, name: &str, path: &Path) -> Result<Vec<i64>> {
    numbers::<Int64Type>(col, name, path)
}

/// A numeric column (or a column of one-element lists) as f64 values.
pub(crate) fn f64s(col: &dyn Array, name: &str, path: &Path) -> Result<Vec<f64>> {
    numbers::<Float64Type>(col, name, path)
}

/// Unwraps a column of one-element lists (how some writers store shape-[1] features).
fn scalars(col: &dyn Array, name: &str, path: &Path) -> Result<ArrayRef> {
    no_nulls(col, name, path)?;
    if matches!(col.data_type(), DataType::FixedSizeList(..) | DataType::List(_) | DataType::LargeList(_)) {
        let values = list_values(col, 1, name, path)?;
        return Ok(values);
    }
    Ok(arrow_array::make_array(col.to_data()))
}

/// The values of a list column whose every row holds `dim` values, row-major.
fn list_values(col: &dyn Array, dim: usize, name: &str, path: &Path) -> Result<ArrayRef> {
    no_nulls(col, name, path)?;
    let rows = col.len();
    let (values, start) = match col.data_type() {
        DataType::FixedSizeList(_, n) => {
            let l = col.as_fixed_size_list();
            if *n as usize != dim {
                return Err(bad(path, format!("column `{name}` holds {n} values per row where {dim} are declared")));
            }
            (l.values().clone(), if rows == 0 { 0 } else { l.value_offset(0) as usize })
        }
        DataType::List(_) => {
            let l = col.as_list::<i32>();
            let o = l.value_offsets();
            check_lengths(o.windows(2).map(|w| (w[1] - w[0]) as usize), dim, name, path)?;
            (l.values().clone(), o[0] as usize)
        }
        DataType::LargeList(_) => {
            let l = col.as_list::<i64>();
            let o = l.value_offsets();
            check_lengths(o.windows(2).map(|w| (w[1] - w[0]) as usize), dim, name, path)?;
            (l.values().clone(), o[0] as usize)
        }
        other => return Err(bad(path, format!("column `{name}` holds {other}, not a list of {dim} values"))),
    };
    let n = rows * dim;
    if start + n > values.len() {
        return Err(bad(path, format!("column `{name}`: list offsets run past its values")));
    }
    Ok(values.slice(start, n))
}

fn check_lengths(lengths: impl Iterator<Item = usize>, dim: usize, name: &str, path: &Path) -> Result<()> {
    for (row, len) in lengths.enumerate() {
        if len != dim {
            return Err(bad(path, format!("column `{name}` row {row} holds {len} values where {dim} are declared")));
        }
    }
    Ok(())
}

/// A column of `dim`-element numeric lists as row-major f32 values `[rows, dim]`.
pub(crate) fn f32_rows(col: &dyn Array, dim: usize, name: &str, path: &Path) -> Result<Vec<f32>> {
    let values = if dim == 1 && col.data_type().is_numeric() {
        arrow_array::make_array(col.to_data())
    } else {
        list_values(col, dim, name, path)?
    };
    if !values.data_type().is_numeric() {
        return Err(bad(path, format!("column `{name}` holds lists of {}, not numbers", values.data_type())));
    }
    let v = cast(&values, &DataType::Float32, name, path)?;
    no_nulls(&v, name, path)?;
    Ok(v.as_primitive::<Float32Type>().values().to_vec())
}

/// A column of nested numeric lists (an image-shaped array feature, e.g. `[H, W, 1]`
/// depth) flattened to row-major f32 values `[rows, prod(shape)]`.
pub(crate) fn f32_nested(col: &dyn Array, shape: &[usize], name: &str, path: &Path) -> Result<Vec<f32>> {
    let Some((&first, rest)) = shape.split_first() else {
        return f32_rows(col, 1, name, path);
    };
    if rest.is_empty() {
        return f32_rows(col, first, name, path);
    }
    let inner = list_values(col, first, name, path)?;
    f32_nested(&inner, rest, name, path)
}

/// A string column (or dictionary-encoded strings) as owned strings.
pub(crate) fn strings(col: &dyn Array, name: &str, path: &Path) -> Result<Vec<String>> {
    no_nulls(col, name, path)?;
    let v = cast(col, &DataType::Utf8, name, path)?;
    Ok(v.as_string::<i32>().iter().map(|s| s.unwrap_or_default().to_string()).collect())
}

/// A column of string lists (v3.0's per-episode `tasks`).
pub(crate) fn string_lists(col: &dyn Array, name: &str, path: &Path) -> Result<Vec<Vec<String>>> {
    no_nulls(col, name, path)?;
    let rows: Vec<ArrayRef> = match col.data_type() {
        DataType::List(_) => {
            col.as_list::<i32>().iter().map(|r| r.ok_or_else(|| bad(path, "a null list"))).collect::<Result<_>>()?
        }
        DataType::LargeList(_) => {
            col.as_list::<i64>().iter().map(|r| r.ok_or_else(|| bad(path, "a null list"))).collect::<Result<_>>()?
        }
        _ => return Ok(strings(col, name, path)?.into_iter().map(|s| vec![s]).collect()),
    };
    rows.iter().map(|r| strings(r, name, path)).collect()
}

/// The encoded bytes of row `row` of an image column (datasets' `Image` feature: a struct
/// of `bytes` and `path`).
pub(crate) fn image_bytes<'a>(col: &'a dyn Array, row: usize, name: &str, path: &Path) -> Result<&'a [u8]> {
    let Some(s) = col.as_struct_opt() else {
        return Err(bad(path, format!("image column `{name}` holds {}, not {{bytes, path}} structs", col.data_type())));
    };
    let bytes =
        s.column_by_name("bytes").ok_or_else(|| bad(path, format!("image column `{name}` has no `bytes` field")))?;
    if bytes.is_null(row) || col.is_null(row) {
        return Err(bad(
            path,
            format!(
                "image column `{name}` row {row} holds no bytes (images stored beside the dataset by path are not read)"
            ),
        ));
    }
    match bytes.data_type() {
        DataType::Binary => Ok(bytes.as_binary::<i32>().value(row)),
        DataType::LargeBinary => Ok(bytes.as_binary::<i64>().value(row)),
        DataType::BinaryView => Ok(bytes.as_binary_view().value(row)),
        other => Err(bad(path, format!("image column `{name}`: `bytes` holds {other}"))),
    }
}
