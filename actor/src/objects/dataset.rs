//! The reference's object datasets as the Hugging Face `datasets` library keeps them on disk:
//! parquet files, one split per file (`data/train-00000-of-00001.parquet`, `test-*.parquet`, or
//! a folder named after the split), one object per row with the columns `id`, `label` and
//! `mesh`, a struct of `vertices` (a list of `[x, y, z]`) and `faces` (a list of vertex-index
//! triples), which tactile-mnist 0.12.0 hands to `trimesh.Trimesh(vertices=..., faces=...)`
//! (`SimpleMeshDataPoint`). A dataset flattened to the columns `mesh.vertices` and
//! `mesh.faces` reads the same. Read with the `parquet` crate's row reader.

use super::ObjectError;
use parquet::file::reader::{FileReader, SerializedFileReader};
use parquet::record::{Field, Row};
use parry3d::shape::TriMesh;
use std::path::{Path, PathBuf};

/// One row: its id, label and mesh.
pub struct DatasetObject {
    /// `file#row (id)`.
    pub name: String,
    /// The `label` column.
    pub label: i64,
    /// The checked mesh.
    pub mesh: TriMesh,
}

/// The parquet files under `dir` (three levels deep at most), sorted.
pub fn parquet_files(dir: &Path) -> Vec<PathBuf> {
    fn walk(dir: &Path, depth: usize, out: &mut Vec<PathBuf>) {
        let Ok(entries) = std::fs::read_dir(dir) else {
            return;
        };
        for entry in entries.flatten() {
            let path = entry.path();
            if path.is_dir() && depth > 0 {
                walk(&path, depth - 1, out);
            } else if path.extension().is_some_and(|e| e == "parquet") {
                out.push(path);
            }
        }
    }
    let mut out = Vec::new();
    walk(dir, 3, &mut out);
    out.sort();
    out
}

/// Whether `file` holds split `split`: its name is the split or starts with `split-`, or its
/// folder is named after the split.
pub fn holds_split(file: &Path, split: &str) -> bool {
    let stem = file.file_stem().and_then(|s| s.to_str()).unwrap_or("");
    let folder = file
        .parent()
        .and_then(|p| p.file_name())
        .and_then(|s| s.to_str())
        .unwrap_or("");
    stem == split || stem.starts_with(&format!("{split}-")) || folder == split
}

/// Every row of `file`, checked; the first bad row is an error naming the file and the row.
///
/// The parquet crate's decoders trust lengths and run counts read from the file, and some
/// damaged files make them panic instead of failing (parquet 57.3.3's RLE decoder indexes past
/// its buffer; `actor/tests/objects.rs`, `a_damaged_dataset_file_is_an_error_naming_it_never_a_crash`).
/// Such a panic is this file's error like any other: nothing read from it is kept.
pub fn read(file: &Path) -> Result<Vec<DatasetObject>, ObjectError> {
    crate::decoder_panic::refuse_panics(
        || read_rows(file),
        |reason| ObjectError::Read {
            path: file.to_owned(),
            message: format!("damaged parquet file: the reader failed ({reason})"),
        },
    )
}

fn read_rows(file: &Path) -> Result<Vec<DatasetObject>, ObjectError> {
    let read_error = |message: String| ObjectError::Read {
        path: file.to_owned(),
        message,
    };
    let handle = std::fs::File::open(file).map_err(|e| read_error(e.to_string()))?;
    let reader = SerializedFileReader::new(handle).map_err(|e| read_error(e.to_string()))?;
    let rows = reader
        .get_row_iter(None)
        .map_err(|e| read_error(e.to_string()))?;
    let mut out = Vec::new();
    for (i, row) in rows.enumerate() {
        let row_error = |message: String| ObjectError::Row {
            path: file.to_owned(),
            row: i + 1,
            message,
        };
        let row = row.map_err(|e| row_error(e.to_string()))?;
        let id = column(&row, "id").map_or_else(|| (i + 1).to_string(), display);
        let label = column(&row, "label")
            .and_then(integer)
            .ok_or_else(|| row_error("no integer `label` column".into()))?;
        let (vertices, faces) = mesh_columns(&row)
            .ok_or_else(|| row_error("no `mesh` struct of `vertices` and `faces`".into()))?;
        let vertices = triples(vertices, number)
            .ok_or_else(|| row_error("`mesh.vertices` is not a list of [x, y, z]".into()))?;
        let faces = triples(faces, integer)
            .ok_or_else(|| row_error("`mesh.faces` is not a list of index triples".into()))?;
        let name = format!("{}#{} (id {id})", file.display(), i + 1);
        let mesh = super::mesh_file::from_parts(&name, vertices, faces)
            .map_err(|e| row_error(e.to_string()))?;
        out.push(DatasetObject { name, label, mesh });
    }
    Ok(out)
}

fn column<'a>(row: &'a Row, name: &str) -> Option<&'a Field> {
    row.get_column_iter()
        .find(|(n, _)| n.as_str() == name)
        .map(|(_, f)| f)
}

/// The `vertices` and `faces` fields: of the `mesh` struct, or flattened columns.
fn mesh_columns(row: &Row) -> Option<(&Field, &Field)> {
    if let Some(Field::Group(mesh)) = column(row, "mesh") {
        return Some((column(mesh, "vertices")?, column(mesh, "faces")?));
    }
    Some((column(row, "mesh.vertices")?, column(row, "mesh.faces")?))
}

fn display(field: &Field) -> String {
    match field {
        Field::Str(s) => s.clone(),
        other => other.to_string(),
    }
}

fn integer(field: &Field) -> Option<i64> {
    Some(match *field {
        Field::Byte(v) => i64::from(v),
        Field::Short(v) => i64::from(v),
        Field::Int(v) => i64::from(v),
        Field::Long(v) => v,
        Field::UByte(v) => i64::from(v),
        Field::UShort(v) => i64::from(v),
        Field::UInt(v) => i64::from(v),
        Field::ULong(v) => i64::try_from(v).ok()?,
        _ => return None,
    })
}

fn number(field: &Field) -> Option<f64> {
    match *field {
        Field::Float(v) => Some(f64::from(v)),
        Field::Double(v) => Some(v),
        _ => integer(field).map(|v| v as f64),
    }
}

/// A list of 3-element lists, each element read by `item`.
fn triples<T: Copy + Default>(field: &Field, item: fn(&Field) -> Option<T>) -> Option<Vec<[T; 3]>> {
    let Field::ListInternal(outer) = field else {
        return None;
    };
    outer
        .elements()
        .iter()
        .map(|e| {
            let Field::ListInternal(inner) = e else {
                return None;
            };
            let [a, b, c] = inner.elements() else {
                return None;
            };
            Some([item(a)?, item(b)?, item(c)?])
        })
        .collect()
}
