//! Numeric CSV files: the proprioception history (`p` rows × `J+F` columns)
//! and a latent vector (one row of `Z` values). Blank lines and lines
//! starting with `#` are skipped; every other cell must be a finite number.

use std::path::Path;

use crate::bounded::read_bounded;
use crate::error::LoadError;

/// Largest CSV file read, in bytes (32 MiB). A history at the largest
/// configuration (4096 rows of 320 values) written with 8 significant
/// digits is about 14 MiB; the paper's is about 10 KiB.
pub const MAX_CSV_BYTES: u64 = 32 << 20;

/// Read a numeric CSV of exactly `rows × cols` cells, row-major. The file
/// is read through [`read_bounded`] with [`MAX_CSV_BYTES`].
pub fn read_matrix(
    path: impl AsRef<Path>,
    rows: usize,
    cols: usize,
) -> Result<Vec<f32>, LoadError> {
    let path = path.as_ref();
    let err = |reason: String| LoadError::Csv {
        path: path.to_path_buf(),
        reason,
    };
    let cells = rows.checked_mul(cols).ok_or_else(|| {
        err(format!(
            "{rows} rows of {cols} values is more cells than can be addressed"
        ))
    })?;
    let bytes = read_bounded(path, MAX_CSV_BYTES, "CSV file")?;
    let text = String::from_utf8(bytes).map_err(|e| {
        err(format!(
            "not UTF-8 text (invalid byte at offset {})",
            e.utf8_error().valid_up_to()
        ))
    })?;
    // Every value takes at least two bytes ("0,"), so the file bounds the
    // allocation whatever `rows × cols` claims.
    let mut values = Vec::with_capacity(cells.min(text.len() / 2 + 1));
    let mut seen_rows = 0;
    for (line_no, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        seen_rows += 1;
        if seen_rows > rows {
            continue;
        }
        let cells: Vec<&str> = line.split(',').map(str::trim).collect();
        if cells.len() != cols {
            return Err(err(format!(
                "line {}: expected {cols} columns, found {}",
                line_no + 1,
                cells.len()
            )));
        }
        for (col, cell) in cells.iter().enumerate() {
            let v: f32 = cell.parse().map_err(|_| {
                err(format!(
                    "line {}, column {}: {cell:?} is not a number",
                    line_no + 1,
                    col + 1
                ))
            })?;
            if !v.is_finite() {
                return Err(err(format!(
                    "line {}, column {}: {cell:?} is not finite",
                    line_no + 1,
                    col + 1
                )));
            }
            values.push(v);
        }
    }
    if seen_rows != rows {
        return Err(err(format!(
            "expected {rows} rows of {cols} values, found {seen_rows} rows"
        )));
    }
    Ok(values)
}

/// Read a proprioception history: `history` rows (oldest first) of `width` values.
pub fn read_proprio(
    path: impl AsRef<Path>,
    history: usize,
    width: usize,
) -> Result<Vec<f32>, LoadError> {
    read_matrix(path, history, width)
}

/// Read a latent vector: one row of `latent_dim` values.
pub fn read_latent(path: impl AsRef<Path>, latent_dim: usize) -> Result<Vec<f32>, LoadError> {
    read_matrix(path, 1, latent_dim)
}

/// Write `rows × cols` values as CSV (used by the demo and tests).
pub fn format_matrix(values: &[f32], cols: usize) -> String {
    values
        .chunks(cols)
        .map(|row| {
            row.iter()
                .map(|v| v.to_string())
                .collect::<Vec<_>>()
                .join(",")
        })
        .collect::<Vec<_>>()
        .join("\n")
        + "\n"
}
