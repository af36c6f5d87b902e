//! Parquet files to arrow batches, and arrow columns to plain Rust values.
//! Every failure becomes a `DatasetError` naming the file and column; nothing panics.

use std::fs::File;
use std::path::Path;

use arrow_array::cast::AsArray;
use arrow_array::types::{
    Float32Type, Float64Type, Int16Type, Int32Type, Int64Type, Int8Type, UInt16Type, UInt32Type,
    UInt64Type, UInt8Type,
};
use arrow_array::{Array, ArrayRef, RecordBatch};
use arrow_schema::DataType;
use parquet::arrow::arrow_reader::{ParquetRecordBatchReaderBuilder, RowSelection, RowSelector};
use parquet::arrow::ProjectionMask;

use super::error::{DatasetError, Result};

fn parquet_err(path: &Path, e: impl std::fmt::Display) -> DatasetError {
    DatasetError::Parquet {
        path: path.to_path_buf(),
        msg: e.to_string(),
    }
}

/// The top-level column names of a parquet file (from its footer only).
pub fn column_names(path: &Path) -> Result<Vec<String>> {
    let file = open(path)?;
    let builder =
        ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| parquet_err(path, e))?;
    Ok(builder
        .schema()
        .fields()
        .iter()
        .map(|f| f.name().clone())
        .collect())
}

fn open(path: &Path) -> Result<File> {
    File::open(path).map_err(|source| DatasetError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// Reads the named top-level columns (all of them for `None`), optionally only `rows`
/// (`(first, count)`), into one list of batches. Names that the file lacks are skipped;
/// the caller checks for them with [`column`].
pub fn read(
    path: &Path,
    columns: Option<&[&str]>,
    rows: Option<(usize, usize)>,
) -> Result<Vec<RecordBatch>> {
    let file = open(path)?;
    let mut builder =
        ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| parquet_err(path, e))?;
    if let Some(names) = columns {
        let schema = builder.schema().clone();
        let roots: Vec<usize> = names
            .iter()
            .filter_map(|n| schema.index_of(n).ok())
            .collect();
        let mask = ProjectionMask::roots(builder.parquet_schema(), roots);
        builder = builder.with_projection(mask);
    }
    if let Some((first, count)) = rows {
        let selection =
            RowSelection::from(vec![RowSelector::skip(first), RowSelector::select(count)]);
        builder = builder.with_row_selection(selection);
    }
    let reader = builder.build().map_err(|e| parquet_err(path, e))?;
    reader
        .map(|b| b.map_err(|e| parquet_err(path, e)))
        .collect()
}

/// The column `name` of every batch, in order.
pub fn column(path: &Path, batches: &[RecordBatch], name: &str) -> Result<Vec<ArrayRef>> {
    batches
        .iter()
        .map(|b| {
            b.column_by_name(name)
                .cloned()
                .ok_or_else(|| DatasetError::Column {
                    path: path.to_path_buf(),
                    column: name.to_string(),
                    msg: "missing".into(),
                })
        })
        .collect()
}

pub fn has_column(batches: &[RecordBatch], name: &str) -> bool {
    batches
        .first()
        .is_some_and(|b| b.column_by_name(name).is_some())
}

fn col_err(path: &Path, column: &str, msg: impl Into<String>) -> DatasetError {
    DatasetError::Column {
        path: path.to_path_buf(),
        column: column.to_string(),
        msg: msg.into(),
    }
}

/// One number per row. Accepts any int/float type, and lists of length 1 (shape `[1]`).
pub fn scalars_f64(path: &Path, name: &str, arrays: &[ArrayRef]) -> Result<Vec<f64>> {
    let mut out = Vec::new();
    for a in arrays {
        match numbers(a) {
            Some(v) => {
                if v.len() != a.len() {
                    return Err(col_err(path, name, "has null values"));
                }
                out.extend(v)
            }
            None => {
                let rows = lists_f64(path, name, std::slice::from_ref(a))?;
                for r in rows {
                    if r.len() != 1 {
                        return Err(col_err(
                            path,
                            name,
                            format!("expected one number per row, got {}", r.len()),
                        ));
                    }
                    out.push(r[0]);
                }
            }
        }
    }
    Ok(out)
}

pub fn scalars_i64(path: &Path, name: &str, arrays: &[ArrayRef]) -> Result<Vec<i64>> {
    scalars_f64(path, name, arrays)?
        .into_iter()
        .map(|v| {
            if v.fract() == 0.0 && v.is_finite() {
                Ok(v as i64)
            } else {
                Err(col_err(path, name, format!("expected an integer, got {v}")))
            }
        })
        .collect()
}

/// The numbers of a flat numeric array without nulls, widened to f64; None for other types.
fn numbers(a: &dyn Array) -> Option<Vec<f64>> {
    // A column with nulls comes back shorter than the array, which callers report.
    let valid = |i: usize| a.is_valid(i);
    macro_rules! prim {
        ($t:ty) => {
            Some(
                a.as_primitive::<$t>()
                    .values()
                    .iter()
                    .enumerate()
                    .filter(|(i, _)| valid(*i))
                    .map(|(_, &v)| v as f64)
                    .collect(),
            )
        };
    }
    match a.data_type() {
        DataType::Float32 => prim!(Float32Type),
        DataType::Float64 => prim!(Float64Type),
        DataType::Int8 => prim!(Int8Type),
        DataType::Int16 => prim!(Int16Type),
        DataType::Int32 => prim!(Int32Type),
        DataType::Int64 => prim!(Int64Type),
        DataType::UInt8 => prim!(UInt8Type),
        DataType::UInt16 => prim!(UInt16Type),
        DataType::UInt32 => prim!(UInt32Type),
        DataType::UInt64 => prim!(UInt64Type),
        _ => None,
    }
}

/// One list of numbers per row (List, LargeList or FixedSizeList of any numeric type).
pub fn lists_f64(path: &Path, name: &str, arrays: &[ArrayRef]) -> Result<Vec<Vec<f64>>> {
    let mut out = Vec::new();
    for a in arrays {
        if a.null_count() > 0 {
            return Err(col_err(path, name, "has null rows"));
        }
        let rows: Vec<ArrayRef> = match a.data_type() {
            DataType::List(_) => a.as_list::<i32>().iter().flatten().collect(),
            DataType::LargeList(_) => a.as_list::<i64>().iter().flatten().collect(),
            DataType::FixedSizeList(_, _) => a.as_fixed_size_list().iter().flatten().collect(),
            other => {
                return Err(col_err(
                    path,
                    name,
                    format!("expected a list of numbers, got {other}"),
                ))
            }
        };
        for r in rows {
            match numbers(&r) {
                Some(v) if v.len() == r.len() => out.push(v),
                Some(_) => return Err(col_err(path, name, "has null values")),
                None => {
                    return Err(col_err(
                        path,
                        name,
                        format!("expected numbers in the list, got {}", r.data_type()),
                    ))
                }
            }
        }
    }
    Ok(out)
}

/// One string per row (Utf8, LargeUtf8 or Utf8View).
pub fn strings(path: &Path, name: &str, arrays: &[ArrayRef]) -> Result<Vec<String>> {
    let mut out = Vec::new();
    for a in arrays {
        out.extend(strings_of(a).ok_or_else(|| {
            col_err(
                path,
                name,
                format!("expected strings without nulls, got {}", a.data_type()),
            )
        })?);
    }
    Ok(out)
}

fn strings_of(a: &dyn Array) -> Option<Vec<String>> {
    if a.null_count() > 0 {
        return None;
    }
    match a.data_type() {
        DataType::Utf8 => Some(
            a.as_string::<i32>()
                .iter()
                .flatten()
                .map(String::from)
                .collect(),
        ),
        DataType::LargeUtf8 => Some(
            a.as_string::<i64>()
                .iter()
                .flatten()
                .map(String::from)
                .collect(),
        ),
        DataType::Utf8View => Some(
            a.as_string_view()
                .iter()
                .flatten()
                .map(String::from)
                .collect(),
        ),
        _ => None,
    }
}

/// One list of strings per row.
pub fn string_lists(path: &Path, name: &str, arrays: &[ArrayRef]) -> Result<Vec<Vec<String>>> {
    let mut out = Vec::new();
    for a in arrays {
        let rows: Vec<Option<ArrayRef>> = match a.data_type() {
            DataType::List(_) => a.as_list::<i32>().iter().collect(),
            DataType::LargeList(_) => a.as_list::<i64>().iter().collect(),
            DataType::FixedSizeList(_, _) => a.as_fixed_size_list().iter().collect(),
            _ => {
                // A plain string column: one task per row.
                out.extend(
                    strings(path, name, std::slice::from_ref(a))?
                        .into_iter()
                        .map(|s| vec![s]),
                );
                continue;
            }
        };
        for r in rows {
            let r = r.ok_or_else(|| col_err(path, name, "has null rows"))?;
            out.push(
                strings_of(&r).ok_or_else(|| col_err(path, name, "expected a list of strings"))?,
            );
        }
    }
    Ok(out)
}

/// An image cell: the encoded bytes, or else the path, of a `{bytes, path}` struct
/// (or a plain binary column).
pub enum ImageCell {
    Bytes(Vec<u8>),
    Path(String),
}

pub fn image_cell(path: &Path, name: &str, a: &dyn Array, row: usize) -> Result<ImageCell> {
    if row >= a.len() {
        return Err(col_err(
            path,
            name,
            format!("row {row} is past the column's {} rows", a.len()),
        ));
    }
    if let Some(b) = binary_at(a, row) {
        return Ok(ImageCell::Bytes(b));
    }
    if let DataType::Struct(_) = a.data_type() {
        let s = a.as_struct();
        if let Some(bytes) = s.column_by_name("bytes") {
            if let Some(b) = binary_at(bytes.as_ref(), row) {
                return Ok(ImageCell::Bytes(b));
            }
        }
        if let Some(p) = s.column_by_name("path") {
            if p.is_valid(row) {
                if let Some(v) = strings_of(&p.slice(row, 1)) {
                    if let Some(first) = v.into_iter().next() {
                        return Ok(ImageCell::Path(first));
                    }
                }
            }
        }
        return Err(col_err(
            path,
            name,
            format!("row {row}: the image struct has neither bytes nor path"),
        ));
    }
    Err(col_err(
        path,
        name,
        format!(
            "expected a {{bytes, path}} image struct, got {}",
            a.data_type()
        ),
    ))
}

fn binary_at(a: &dyn Array, row: usize) -> Option<Vec<u8>> {
    if !a.is_valid(row) {
        return None;
    }
    match a.data_type() {
        DataType::Binary => Some(a.as_binary::<i32>().value(row).to_vec()),
        DataType::LargeBinary => Some(a.as_binary::<i64>().value(row).to_vec()),
        DataType::BinaryView => Some(a.as_binary_view().value(row).to_vec()),
        _ => None,
    }
}
