//! Parquet files as named columns, in the shapes LeRobot uses: scalars, fixed-size or variable
//! lists of numbers (state, action, token ids), strings (tasks, CoT) and image structs
//! `{bytes, path}`. Reading converts every supported Arrow type to one of [`Column`]'s forms;
//! writing builds the Arrow arrays LeRobot/HF `datasets` write (fixed-size float lists).

use crate::{DataError, Result};
use arrow_array::builder::{
    BinaryBuilder, FixedSizeListBuilder, Float32Builder, Int64Builder, ListBuilder, StringBuilder,
};
use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, Int32Type, Int64Type};
use arrow_array::{Array, ArrayRef, RecordBatch, StructArray};
use arrow_schema::{DataType, Field, Fields, Schema};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::{ArrowWriter, ProjectionMask};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// One column, converted.
#[derive(Debug, Clone, PartialEq)]
pub enum Column {
    /// Numbers, `width` per row (1 for scalars), row-major.
    F32 {
        width: usize,
        values: Vec<f32>,
    },
    I64(Vec<i64>),
    /// Variable-length integer lists (token ids).
    I64Lists(Vec<Vec<i64>>),
    Str(Vec<Option<String>>),
    /// Lists of strings (v3.0 episode metadata's `tasks`).
    StrLists(Vec<Vec<String>>),
    /// Encoded image bytes (PNG/JPEG) from `{bytes, path}` structs or plain binary.
    Bytes(Vec<Option<Vec<u8>>>),
    /// A type we do not read; kept so messages can name it.
    Unsupported(String),
}

impl Column {
    pub fn len(&self) -> usize {
        match self {
            Column::F32 { width, values } => values.len() / (*width).max(1),
            Column::I64(v) => v.len(),
            Column::I64Lists(v) => v.len(),
            Column::Str(v) => v.len(),
            Column::StrLists(v) => v.len(),
            Column::Bytes(v) => v.len(),
            Column::Unsupported(_) => 0,
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn append(&mut self, other: Column) -> std::result::Result<(), String> {
        match (self, other) {
            (
                Column::F32 { width, values },
                Column::F32 {
                    width: w,
                    values: v,
                },
            ) if *width == w => values.extend(v),
            (Column::I64(a), Column::I64(b)) => a.extend(b),
            (Column::I64Lists(a), Column::I64Lists(b)) => a.extend(b),
            (Column::Str(a), Column::Str(b)) => a.extend(b),
            (Column::StrLists(a), Column::StrLists(b)) => a.extend(b),
            (Column::Bytes(a), Column::Bytes(b)) => a.extend(b),
            (Column::Unsupported(_), Column::Unsupported(_)) => {}
            (a, b) => {
                return Err(format!(
                    "column changes type between batches ({a:?} vs {b:?})"
                ))
            }
        }
        Ok(())
    }
}

/// A parquet file read into memory.
#[derive(Debug, Clone)]
pub struct Table {
    pub path: PathBuf,
    pub rows: usize,
    pub columns: BTreeMap<String, Column>,
}

impl Table {
    pub fn read(path: &Path) -> Result<Self> {
        Self::read_except(path, &[])
    }

    /// Reads every column but the top-level columns named in `skip` (e.g. camera images, which
    /// [`crate::lazy_images::LazyImages`] reads by row when asked).
    pub fn read_except(path: &Path, skip: &[String]) -> Result<Self> {
        let err = |message: String| DataError::Parquet {
            path: path.to_owned(),
            message,
        };
        let file = std::fs::File::open(path).map_err(|e| DataError::io(path, e))?;
        let builder =
            ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| err(e.to_string()))?;
        let schema = builder.parquet_schema();
        let roots: Vec<usize> = schema
            .root_schema()
            .get_fields()
            .iter()
            .enumerate()
            .filter(|(_, f)| !skip.iter().any(|s| s == f.name()))
            .map(|(i, _)| i)
            .collect();
        let mask = ProjectionMask::roots(schema, roots);
        let reader = builder
            .with_projection(mask)
            .build()
            .map_err(|e| err(e.to_string()))?;
        let mut columns: BTreeMap<String, Column> = BTreeMap::new();
        let mut rows = 0;
        for batch in reader {
            let batch = batch.map_err(|e| err(e.to_string()))?;
            rows += batch.num_rows();
            for (field, array) in batch.schema().fields().iter().zip(batch.columns()) {
                let column = convert(array.as_ref())
                    .map_err(|m| err(format!("column `{}`: {m}", field.name())))?;
                match columns.get_mut(field.name()) {
                    Some(existing) => existing
                        .append(column)
                        .map_err(|m| err(format!("column `{}`: {m}", field.name())))?,
                    None => {
                        columns.insert(field.name().clone(), column);
                    }
                }
            }
        }
        Ok(Self {
            path: path.to_owned(),
            rows,
            columns,
        })
    }

    /// The column `key`, or an error naming the file and the columns it has.
    pub fn column(&self, key: &str) -> Result<&Column> {
        self.columns.get(key).ok_or_else(|| {
            DataError::format(
                &self.path,
                format!(
                    "no column `{key}` (columns: {})",
                    self.columns.keys().cloned().collect::<Vec<_>>().join(", ")
                ),
            )
        })
    }

    pub fn i64(&self, key: &str) -> Result<&[i64]> {
        match self.column(key)? {
            Column::I64(v) => Ok(v),
            other => Err(DataError::format(
                &self.path,
                format!("column `{key}` is {}, expected integers", kind(other)),
            )),
        }
    }

    pub fn f32(&self, key: &str) -> Result<(usize, &[f32])> {
        match self.column(key)? {
            Column::F32 { width, values } => Ok((*width, values)),
            other => Err(DataError::format(
                &self.path,
                format!("column `{key}` is {}, expected numbers", kind(other)),
            )),
        }
    }

    pub fn strings(&self, key: &str) -> Result<&[Option<String>]> {
        match self.column(key)? {
            Column::Str(v) => Ok(v),
            other => Err(DataError::format(
                &self.path,
                format!("column `{key}` is {}, expected strings", kind(other)),
            )),
        }
    }
}

pub(crate) fn kind(c: &Column) -> String {
    match c {
        Column::F32 { width, .. } => format!("float[{width}]"),
        Column::I64(_) => "int64".into(),
        Column::I64Lists(_) => "list<int64>".into(),
        Column::Str(_) => "string".into(),
        Column::StrLists(_) => "list<string>".into(),
        Column::Bytes(_) => "binary".into(),
        Column::Unsupported(t) => format!("unsupported type {t}"),
    }
}

pub(crate) fn convert(array: &dyn Array) -> std::result::Result<Column, String> {
    Ok(match array.data_type() {
        DataType::Float32 => Column::F32 {
            width: 1,
            values: array.as_primitive::<Float32Type>().values().to_vec(),
        },
        DataType::Float64 => Column::F32 {
            width: 1,
            values: array
                .as_primitive::<Float64Type>()
                .values()
                .iter()
                .map(|&v| v as f32)
                .collect(),
        },
        DataType::Int64 => Column::I64(array.as_primitive::<Int64Type>().values().to_vec()),
        DataType::Int32 => Column::I64(
            array
                .as_primitive::<Int32Type>()
                .values()
                .iter()
                .map(|&v| i64::from(v))
                .collect(),
        ),
        DataType::Boolean => Column::I64(
            array
                .as_boolean()
                .iter()
                .map(|v| i64::from(v.unwrap_or(false)))
                .collect(),
        ),
        DataType::Utf8 => Column::Str(
            array
                .as_string::<i32>()
                .iter()
                .map(|s| s.map(str::to_owned))
                .collect(),
        ),
        DataType::LargeUtf8 => Column::Str(
            array
                .as_string::<i64>()
                .iter()
                .map(|s| s.map(str::to_owned))
                .collect(),
        ),
        DataType::Binary => Column::Bytes(
            array
                .as_binary::<i32>()
                .iter()
                .map(|b| b.map(<[u8]>::to_vec))
                .collect(),
        ),
        DataType::LargeBinary => Column::Bytes(
            array
                .as_binary::<i64>()
                .iter()
                .map(|b| b.map(<[u8]>::to_vec))
                .collect(),
        ),
        DataType::FixedSizeList(_, n) => {
            let list = array.as_fixed_size_list();
            numbers_or_ids(
                list.values().as_ref(),
                (0..list.len())
                    .map(|i| (i * *n as usize, *n as usize))
                    .collect(),
            )?
        }
        DataType::List(_) => {
            let list = array.as_list::<i32>();
            let offsets = list.value_offsets();
            let spans = offsets
                .windows(2)
                .map(|w| (w[0] as usize, (w[1] - w[0]) as usize))
                .collect();
            numbers_or_ids(list.values().as_ref(), spans)?
        }
        DataType::Struct(fields) if fields.iter().any(|f| f.name() == "bytes") => {
            let st = array.as_struct();
            let bytes = st
                .column_by_name("bytes")
                .ok_or("image struct without `bytes`")?;
            match convert(bytes.as_ref())? {
                Column::Bytes(v) => Column::Bytes(v),
                other => return Err(format!("image `bytes` field is {}", kind(&other))),
            }
        }
        other => Column::Unsupported(other.to_string()),
    })
}

/// A list column: float lists become fixed-width rows (all rows must agree), integer lists
/// stay lists. `spans` are (offset, length) per row into `values`.
fn numbers_or_ids(
    values: &dyn Array,
    spans: Vec<(usize, usize)>,
) -> std::result::Result<Column, String> {
    let floats: Option<Vec<f32>> = match values.data_type() {
        DataType::Float32 => Some(values.as_primitive::<Float32Type>().values().to_vec()),
        DataType::Float64 => Some(
            values
                .as_primitive::<Float64Type>()
                .values()
                .iter()
                .map(|&v| v as f32)
                .collect(),
        ),
        _ => None,
    };
    if let Some(flat) = floats {
        let width = spans.first().map_or(0, |s| s.1);
        if let Some((row, s)) = spans.iter().enumerate().find(|(_, s)| s.1 != width) {
            return Err(format!("row {row} has {} values, row 0 has {width}", s.1));
        }
        let mut out = Vec::with_capacity(width * spans.len());
        for (start, len) in spans {
            out.extend_from_slice(
                flat.get(start..start + len)
                    .ok_or("list offsets out of range")?,
            );
        }
        return Ok(Column::F32 { width, values: out });
    }
    if matches!(values.data_type(), DataType::Utf8 | DataType::LargeUtf8) {
        let strings = match convert(values)? {
            Column::Str(v) => v,
            other => return Err(format!("string list values read as {}", kind(&other))),
        };
        return spans
            .into_iter()
            .map(|(start, len)| {
                strings
                    .get(start..start + len)
                    .map(|s| s.iter().map(|x| x.clone().unwrap_or_default()).collect())
                    .ok_or_else(|| "list offsets out of range".to_owned())
            })
            .collect::<std::result::Result<_, _>>()
            .map(Column::StrLists);
    }
    let ints: Vec<i64> = match values.data_type() {
        DataType::Int64 => values.as_primitive::<Int64Type>().values().to_vec(),
        DataType::Int32 => values
            .as_primitive::<Int32Type>()
            .values()
            .iter()
            .map(|&v| i64::from(v))
            .collect(),
        other => return Ok(Column::Unsupported(format!("list<{other}>"))),
    };
    spans
        .into_iter()
        .map(|(start, len)| {
            ints.get(start..start + len)
                .map(<[i64]>::to_vec)
                .ok_or_else(|| "list offsets out of range".to_owned())
        })
        .collect::<std::result::Result<_, _>>()
        .map(Column::I64Lists)
}

/// Rows per row group of a file holding images.
pub const IMAGE_ROWS_PER_GROUP: usize = 100;
/// Rows per data page of a file holding images (best effort: parquet checks it per batch).
pub const IMAGE_ROWS_PER_PAGE: usize = 4;

/// Writes `columns` (all of `rows` rows) as one parquet file (snappy), atomically.
pub fn write(path: &Path, columns: &[(&str, &Column)]) -> Result<()> {
    write_with_metadata(path, columns, std::collections::HashMap::new())
}

/// As [`write`], with Arrow schema metadata (e.g. the `pandas` key that makes pandas restore a
/// column as the DataFrame index).
pub fn write_with_metadata(
    path: &Path,
    columns: &[(&str, &Column)],
    metadata: std::collections::HashMap<String, String>,
) -> Result<()> {
    let err = |message: String| DataError::Parquet {
        path: path.to_owned(),
        message,
    };
    let mut fields = Vec::new();
    let mut arrays: Vec<ArrayRef> = Vec::new();
    for (name, column) in columns {
        let array = to_arrow(column).map_err(|m| err(format!("column `{name}`: {m}")))?;
        fields.push(Field::new(*name, array.data_type().clone(), true));
        arrays.push(array);
    }
    let schema = Arc::new(Schema::new_with_metadata(fields, metadata));
    let batch = RecordBatch::try_new(schema.clone(), arrays).map_err(|e| err(e.to_string()))?;
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent).map_err(|e| DataError::io(parent, e))?;
    }
    let tmp = path.with_extension("parquet.tmp");
    let file = std::fs::File::create(&tmp).map_err(|e| DataError::io(&tmp, e))?;
    let mut props = parquet::file::properties::WriterProperties::builder()
        .set_compression(parquet::basic::Compression::SNAPPY);
    if columns.iter().any(|(_, c)| matches!(c, Column::Bytes(_))) {
        // Images: row groups of 100 rows as Hugging Face `datasets` writes image datasets, and
        // pages of a few rows, so that a reader with the page index reads a few images for one
        // (`crate::lazy_images`) rather than a whole column chunk.
        props = props
            .set_max_row_group_row_count(Some(IMAGE_ROWS_PER_GROUP))
            .set_write_batch_size(IMAGE_ROWS_PER_PAGE)
            .set_data_page_row_count_limit(IMAGE_ROWS_PER_PAGE);
    }
    let props = props.build();
    let mut writer =
        ArrowWriter::try_new(file, schema, Some(props)).map_err(|e| err(e.to_string()))?;
    writer.write(&batch).map_err(|e| err(e.to_string()))?;
    writer.close().map_err(|e| err(e.to_string()))?;
    std::fs::rename(&tmp, path).map_err(|e| DataError::io(path, e))
}

fn to_arrow(column: &Column) -> std::result::Result<ArrayRef, String> {
    Ok(match column {
        Column::F32 { width: 1, values } => {
            Arc::new(arrow_array::Float32Array::from(values.clone()))
        }
        Column::F32 { width, values } => {
            let mut b = FixedSizeListBuilder::new(Float32Builder::new(), *width as i32);
            for row in values.chunks(*width) {
                b.values().append_slice(row);
                b.append(true);
            }
            Arc::new(b.finish())
        }
        Column::I64(v) => Arc::new(arrow_array::Int64Array::from(v.clone())),
        Column::I64Lists(rows) => {
            let mut b = ListBuilder::new(Int64Builder::new());
            for row in rows {
                b.values().append_slice(row);
                b.append(true);
            }
            Arc::new(b.finish())
        }
        Column::Str(v) => {
            let mut b = StringBuilder::new();
            for s in v {
                b.append_option(s.as_deref());
            }
            Arc::new(b.finish())
        }
        Column::StrLists(rows) => {
            let mut b = ListBuilder::new(StringBuilder::new());
            for row in rows {
                for s in row {
                    b.values().append_value(s);
                }
                b.append(true);
            }
            Arc::new(b.finish())
        }
        Column::Bytes(v) => {
            // LeRobot's image feature: struct {bytes: binary, path: string}
            let mut bytes = BinaryBuilder::new();
            let mut paths = StringBuilder::new();
            for b in v {
                bytes.append_option(b.as_deref());
                paths.append_null();
            }
            let fields = Fields::from(vec![
                Field::new("bytes", DataType::Binary, true),
                Field::new("path", DataType::Utf8, true),
            ]);
            let arrays: Vec<ArrayRef> = vec![Arc::new(bytes.finish()), Arc::new(paths.finish())];
            Arc::new(StructArray::try_new(fields, arrays, None).map_err(|e| e.to_string())?)
        }
        Column::Unsupported(t) => return Err(format!("cannot write unsupported type {t}")),
    })
}
