//! Camera images stored in parquet (PNG/JPEG bytes), read when a batch asks for them: only the
//! row groups holding the wanted rows, and within them only the pages that hold those rows
//! when the file has a page index (parquet-rs and pyarrow ≥ 13 write one). A dataset's images
//! therefore never sit in memory all at once; the rest of each data file is small and is read
//! eagerly by [`crate::table::Table`].

use crate::table::{convert, kind, Column};
use crate::{DataError, Result};
use parquet::arrow::arrow_reader::{
    ArrowReaderMetadata, ArrowReaderOptions, ParquetRecordBatchReaderBuilder, RowSelection,
    RowSelector,
};
use parquet::arrow::ProjectionMask;
use parquet::file::metadata::PageIndexPolicy;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The image columns of one parquet file, opened for reads by row.
pub struct LazyImages {
    path: PathBuf,
    metadata: ArrowReaderMetadata,
    /// The first row of each row group, and the file's row count last.
    group_starts: Vec<usize>,
    /// Camera feature -> the leaf column holding its encoded bytes.
    leaves: BTreeMap<String, usize>,
}

impl LazyImages {
    /// Reads the footer (and page index) of `path` and finds the columns `keys`: an image
    /// struct `{bytes, path}` as LeRobot writes it, or plain binary.
    pub fn open(path: &Path, keys: &[String]) -> Result<Self> {
        let err = |message: String| DataError::Parquet {
            path: path.to_owned(),
            message,
        };
        let file = std::fs::File::open(path).map_err(|e| DataError::io(path, e))?;
        let metadata = ArrowReaderMetadata::load(
            &file,
            // where the page locations are (the offset index): what row selection skips with
            ArrowReaderOptions::new().with_offset_index_policy(PageIndexPolicy::Optional),
        )
        .map_err(|e| err(e.to_string()))?;
        let parquet = metadata.metadata();
        let mut group_starts = vec![0usize];
        for g in parquet.row_groups() {
            let last = *group_starts.last().unwrap_or(&0);
            group_starts.push(last + g.num_rows().max(0) as usize);
        }
        let schema = parquet.file_metadata().schema_descr();
        let mut leaves = BTreeMap::new();
        for key in keys {
            let leaf = (0..schema.num_columns()).find(|&i| {
                let parts = schema.column(i).path().parts().to_vec();
                parts == [key.clone(), "bytes".to_owned()] || parts == [key.clone()]
            });
            let Some(leaf) = leaf else {
                let names: Vec<String> = (0..schema.num_columns())
                    .map(|i| schema.column(i).path().string())
                    .collect();
                return Err(err(format!(
                    "no image column `{key}` (an image struct with `bytes`, or binary); the \
                     file's columns: {}",
                    names.join(", ")
                )));
            };
            leaves.insert(key.clone(), leaf);
        }
        Ok(Self {
            path: path.to_owned(),
            metadata,
            group_starts,
            leaves,
        })
    }

    pub fn rows(&self) -> usize {
        *self.group_starts.last().unwrap_or(&0)
    }

    fn err(&self, message: String) -> DataError {
        DataError::Parquet {
            path: self.path.clone(),
            message,
        }
    }

    /// The row group holding `row`.
    fn group_of(&self, row: usize) -> usize {
        self.group_starts.partition_point(|&start| start <= row) - 1
    }

    /// The encoded bytes of image column `key` at `rows` (any order, repeats allowed), `None`
    /// where the row holds no image.
    pub fn read(&self, key: &str, rows: &[usize]) -> Result<Vec<Option<Vec<u8>>>> {
        let leaf = *self
            .leaves
            .get(key)
            .ok_or_else(|| self.err(format!("`{key}` is not one of the image columns opened")))?;
        if let Some(&bad) = rows.iter().find(|&&r| r >= self.rows()) {
            return Err(self.err(format!("row {bad} is past the end ({} rows)", self.rows())));
        }
        let mut wanted: Vec<usize> = rows.to_vec();
        wanted.sort_unstable();
        wanted.dedup();
        if wanted.is_empty() {
            return Ok(Vec::new());
        }
        // the row groups to read, and within them (concatenated) which rows to keep
        let mut groups: Vec<usize> = wanted.iter().map(|&r| self.group_of(r)).collect();
        groups.dedup();
        let mut selectors = Vec::new();
        let mut next = wanted.iter().peekable();
        for &g in &groups {
            let (start, end) = (self.group_starts[g], self.group_starts[g + 1]);
            let mut cursor = start;
            while let Some(&&row) = next.peek() {
                if row >= end {
                    break;
                }
                if row > cursor {
                    selectors.push(RowSelector::skip(row - cursor));
                }
                selectors.push(RowSelector::select(1));
                cursor = row + 1;
                next.next();
            }
            if end > cursor {
                selectors.push(RowSelector::skip(end - cursor));
            }
        }
        let file = std::fs::File::open(&self.path).map_err(|e| DataError::io(&self.path, e))?;
        let schema = self.metadata.metadata().file_metadata().schema_descr();
        let reader =
            ParquetRecordBatchReaderBuilder::new_with_metadata(file, self.metadata.clone())
                .with_row_groups(groups)
                .with_projection(ProjectionMask::leaves(schema, [leaf]))
                .with_row_selection(RowSelection::from(selectors))
                .build()
                .map_err(|e| self.err(e.to_string()))?;
        let mut bytes: Vec<Option<Vec<u8>>> = Vec::with_capacity(wanted.len());
        for batch in reader {
            let batch = batch.map_err(|e| self.err(format!("column `{key}`: {e}")))?;
            let column = batch.column(0);
            match convert(column.as_ref()).map_err(|m| self.err(format!("column `{key}`: {m}")))? {
                Column::Bytes(v) => bytes.extend(v),
                other => {
                    return Err(self.err(format!(
                        "column `{key}` holds {}, not image bytes",
                        kind(&other)
                    )))
                }
            }
        }
        if bytes.len() != wanted.len() {
            return Err(self.err(format!(
                "column `{key}`: asked for {} rows, read {}",
                wanted.len(),
                bytes.len()
            )));
        }
        // every requested row is in `wanted`, so the search always finds it
        Ok(rows
            .iter()
            .map(|r| bytes[wanted.binary_search(r).unwrap_or(0)].clone())
            .collect())
    }
}
