//! Reading the small CSV files the stages write (a header row, then values;
//! a field may be double-quoted when it holds commas).

use std::collections::HashMap;
use std::path::Path;

/// A CSV file as rows of named fields.
pub struct Table {
    pub header: Vec<String>,
    pub rows: Vec<Vec<String>>,
    index: HashMap<String, usize>,
}

#[derive(Debug, thiserror::Error)]
pub enum CsvError {
    #[error("cannot read {path}: {source}")]
    Read { path: String, source: std::io::Error },
    #[error("{path} is empty: the stage that writes it did not start")]
    Empty { path: String },
    #[error("{path} has no column {column:?}")]
    NoColumn { path: String, column: String },
}

impl Table {
    pub fn read(path: &Path) -> Result<Table, CsvError> {
        let text = std::fs::read_to_string(path).map_err(|source| CsvError::Read { path: path.display().to_string(), source })?;
        let mut lines = text.lines().filter(|l| !l.trim().is_empty());
        let header: Vec<String> = split(lines.next().ok_or(CsvError::Empty { path: path.display().to_string() })?);
        // A row cut short by a killed stage is ignored, not misread.
        let rows = lines.map(split).filter(|r| r.len() == header.len()).collect();
        let index = header.iter().enumerate().map(|(i, h)| (h.clone(), i)).collect();
        Ok(Table { header, rows, index })
    }

    /// The position of `column`, or an error naming the file.
    pub fn column(&self, column: &str, path: &Path) -> Result<usize, CsvError> {
        self.index.get(column).copied().ok_or_else(|| CsvError::NoColumn { path: path.display().to_string(), column: column.into() })
    }
}

fn split(line: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut field = String::new();
    let mut quoted = false;
    for c in line.chars() {
        match c {
            '"' => quoted = !quoted,
            ',' if !quoted => out.push(std::mem::take(&mut field)),
            _ => field.push(c),
        }
    }
    out.push(field);
    out
}

#[cfg(test)]
mod tests {
    #[test]
    fn quoted_fields_keep_their_commas() {
        assert_eq!(super::split("1,\"a, b\",3"), ["1", "a, b", "3"]);
        assert_eq!(super::split("1,,3"), ["1", "", "3"]);
    }
}
