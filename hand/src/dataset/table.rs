//! Parquet tables through the `parquet` crate's low-level column writer
//! (no arrow): one row group per file, plain required columns and
//! three-level `LIST` columns, as pyarrow reads them.

use std::io::Write;
use std::sync::Arc;

use parquet::basic::{LogicalType, Repetition, Type as PhysicalType};
use parquet::data_type::{ByteArray, ByteArrayType, DoubleType, FloatType, Int64Type};
use parquet::errors::ParquetError;
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use parquet::file::writer::SerializedFileWriter;
use parquet::schema::types::{Type, TypePtr};

/// One column's values, one entry (or one list) per row.
pub(crate) enum Column<'a> {
    /// `int64`.
    I64(&'a [i64]),
    /// `float32`.
    F32(&'a [f32]),
    /// `float64`.
    F64(&'a [f64]),
    /// UTF-8 strings.
    Str(&'a [String]),
    /// `list<float32>` of the same `width` in every row; `values` is
    /// row-major, `rows × width`.
    F32List {
        /// Every row's values, row after row.
        values: &'a [f32],
        /// Values per row.
        width: usize,
    },
    /// `list<string>`.
    StrList(&'a [Vec<String>]),
}

impl Column<'_> {
    fn rows(&self) -> usize {
        match self {
            Column::I64(v) => v.len(),
            Column::F32(v) => v.len(),
            Column::F64(v) => v.len(),
            Column::Str(v) => v.len(),
            Column::F32List { values, width } => values.len().checked_div(*width).unwrap_or(0),
            Column::StrList(v) => v.len(),
        }
    }

    fn schema(&self, name: &str) -> Result<TypePtr, ParquetError> {
        let leaf = |physical, logical: Option<LogicalType>, name: &str, rep| {
            Type::primitive_type_builder(name, physical)
                .with_repetition(rep)
                .with_logical_type(logical)
                .build()
                .map(Arc::new)
        };
        let list = |element: TypePtr| -> Result<TypePtr, ParquetError> {
            let repeated = Type::group_type_builder("list")
                .with_repetition(Repetition::REPEATED)
                .with_fields(vec![element])
                .build()?;
            Type::group_type_builder(name)
                .with_repetition(Repetition::REQUIRED)
                .with_logical_type(Some(LogicalType::List))
                .with_fields(vec![Arc::new(repeated)])
                .build()
                .map(Arc::new)
        };
        let req = Repetition::REQUIRED;
        match self {
            Column::I64(_) => leaf(PhysicalType::INT64, None, name, req),
            Column::F32(_) => leaf(PhysicalType::FLOAT, None, name, req),
            Column::F64(_) => leaf(PhysicalType::DOUBLE, None, name, req),
            Column::Str(_) => leaf(
                PhysicalType::BYTE_ARRAY,
                Some(LogicalType::String),
                name,
                req,
            ),
            Column::F32List { .. } => list(leaf(PhysicalType::FLOAT, None, "element", req)?),
            Column::StrList(_) => list(leaf(
                PhysicalType::BYTE_ARRAY,
                Some(LogicalType::String),
                "element",
                req,
            )?),
        }
    }
}

/// Repetition and definition levels of a column of lists with these
/// lengths (an empty list is one entry with definition level 0).
fn list_levels(lengths: impl Iterator<Item = usize>) -> (Vec<i16>, Vec<i16>) {
    let (mut def, mut rep) = (Vec::new(), Vec::new());
    for n in lengths {
        if n == 0 {
            def.push(0);
            rep.push(0);
        }
        for i in 0..n {
            def.push(1);
            rep.push(i16::from(i > 0));
        }
    }
    (def, rep)
}

/// Writes `columns` (all of the same row count) as one parquet file with
/// one row group, the `metadata` key-value pairs in its footer; returns
/// the flushed output.
pub(crate) fn write_table<W: Write + Send>(
    out: W,
    columns: &[(&str, Column<'_>)],
    metadata: Vec<KeyValue>,
) -> Result<W, ParquetError> {
    let rows = columns.first().map_or(0, |(_, c)| c.rows());
    if let Some((name, _)) = columns.iter().find(|(_, c)| c.rows() != rows) {
        return Err(ParquetError::General(format!(
            "column {name} has a different row count than the first ({rows})"
        )));
    }
    let fields = columns
        .iter()
        .map(|(name, c)| c.schema(name))
        .collect::<Result<Vec<_>, _>>()?;
    let schema = Arc::new(
        Type::group_type_builder("schema")
            .with_fields(fields)
            .build()?,
    );
    let props = Arc::new(
        WriterProperties::builder()
            .set_created_by(format!("autograsp {}", env!("CARGO_PKG_VERSION")))
            .set_key_value_metadata((!metadata.is_empty()).then_some(metadata))
            .build(),
    );
    let mut writer = SerializedFileWriter::new(out, schema, props)?;
    let mut group = writer.next_row_group()?;
    for (_, column) in columns {
        let Some(mut col) = group.next_column()? else {
            return Err(ParquetError::General(
                "fewer columns than the schema".into(),
            ));
        };
        match column {
            Column::I64(v) => {
                col.typed::<Int64Type>().write_batch(v, None, None)?;
            }
            Column::F32(v) => {
                col.typed::<FloatType>().write_batch(v, None, None)?;
            }
            Column::F64(v) => {
                col.typed::<DoubleType>().write_batch(v, None, None)?;
            }
            Column::Str(v) => {
                let bytes: Vec<ByteArray> = v.iter().map(|s| ByteArray::from(s.as_str())).collect();
                col.typed::<ByteArrayType>()
                    .write_batch(&bytes, None, None)?;
            }
            Column::F32List { values, width } => {
                let (def, rep) = list_levels(std::iter::repeat_n(*width, rows));
                col.typed::<FloatType>()
                    .write_batch(values, Some(&def), Some(&rep))?;
            }
            Column::StrList(v) => {
                let (def, rep) = list_levels(v.iter().map(Vec::len));
                let bytes: Vec<ByteArray> = v
                    .iter()
                    .flatten()
                    .map(|s| ByteArray::from(s.as_str()))
                    .collect();
                col.typed::<ByteArrayType>()
                    .write_batch(&bytes, Some(&def), Some(&rep))?;
            }
        }
        col.close()?;
    }
    group.close()?;
    // Writes the footer, then gives the output back.
    let mut out = writer.into_inner()?;
    out.flush()?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn list_levels_mark_row_starts_and_empty_lists() {
        let (def, rep) = list_levels([2, 0, 1].into_iter());
        assert_eq!(def, [1, 1, 0, 1]);
        assert_eq!(rep, [0, 1, 0, 0]);
    }

    #[test]
    fn mismatched_row_counts_are_refused() {
        let a = [1i64, 2];
        let b = [1.0f32];
        let mut out = Vec::new();
        let err = write_table(
            &mut out,
            &[("a", Column::I64(&a)), ("b", Column::F32(&b))],
            Vec::new(),
        )
        .unwrap_err();
        assert!(err.to_string().contains("column b"), "{err}");
    }
}
