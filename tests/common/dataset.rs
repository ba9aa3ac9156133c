//! Parquet files in the schema of the reference's Hugging Face mesh datasets (what `datasets`
//! and pyarrow write: every field optional, lists in the three-level LIST layout), for the tests
//! of `tap_actor::objects` and of training on a dataset. Shared by the workspace's tests and
//! the actor crate's (`#[path]`).
#![allow(dead_code)]

use std::path::Path;

/// The schema `datasets` (pyarrow) writes for the reference's mesh datasets: every field
/// optional, lists in the three-level LIST layout.
const DATASET_SCHEMA: &str = "
message schema {
  optional binary id (STRING);
  optional int64 label;
  optional group mesh {
    optional group vertices (LIST) {
      repeated group list {
        optional group element (LIST) { repeated group list { optional float element; } }
      }
    }
    optional group faces (LIST) {
      repeated group list {
        optional group element (LIST) { repeated group list { optional int64 element; } }
      }
    }
  }
}";

/// Definition and repetition levels of the leaves of a list of lists per row (the schema's
/// six optional or repeated levels above a leaf; an empty outer list stops at level 2).
fn nested_levels<T: Copy>(rows: &[Vec<Vec<T>>]) -> (Vec<T>, Vec<i16>, Vec<i16>) {
    let (mut values, mut def, mut rep) = (Vec::new(), Vec::new(), Vec::new());
    for row in rows {
        if row.is_empty() {
            def.push(2);
            rep.push(0);
        }
        for (i, inner) in row.iter().enumerate() {
            for (j, v) in inner.iter().enumerate() {
                values.push(*v);
                def.push(6);
                rep.push(if i == 0 && j == 0 {
                    0
                } else if j == 0 {
                    1
                } else {
                    2
                });
            }
        }
    }
    (values, def, rep)
}

/// One object of a dataset: its id, label and mesh.
pub struct Row {
    /// The `id` column.
    pub id: String,
    /// The `label` column.
    pub label: i64,
    /// `mesh.vertices` (m).
    pub vertices: Vec<[f64; 3]>,
    /// `mesh.faces`.
    pub faces: Vec<[usize; 3]>,
}

/// Writes `rows` as a parquet file in the datasets' schema, snappy-compressed as pyarrow does.
pub fn write(path: &Path, rows: &[Row]) {
    use parquet::data_type::{ByteArray, ByteArrayType, FloatType, Int64Type};
    use parquet::file::properties::WriterProperties;
    use parquet::file::writer::SerializedFileWriter;
    use std::sync::Arc;
    let schema = Arc::new(parquet::schema::parser::parse_message_type(DATASET_SCHEMA).unwrap());
    let props = Arc::new(
        WriterProperties::builder()
            .set_compression(parquet::basic::Compression::SNAPPY)
            .build(),
    );
    let file = std::fs::File::create(path).unwrap();
    let mut writer = SerializedFileWriter::new(file, schema, props).unwrap();
    let mut group = writer.next_row_group().unwrap();
    let ones = vec![1i16; rows.len()];
    let ids: Vec<ByteArray> = rows
        .iter()
        .map(|r| ByteArray::from(r.id.as_str()))
        .collect();
    let labels: Vec<i64> = rows.iter().map(|r| r.label).collect();
    let vertices: Vec<Vec<Vec<f32>>> = rows
        .iter()
        .map(|r| {
            r.vertices
                .iter()
                .map(|v| v.iter().map(|&c| c as f32).collect())
                .collect()
        })
        .collect();
    let faces: Vec<Vec<Vec<i64>>> = rows
        .iter()
        .map(|r| {
            r.faces
                .iter()
                .map(|f| f.iter().map(|&k| k as i64).collect())
                .collect()
        })
        .collect();
    let mut column = group.next_column().unwrap().unwrap();
    column
        .typed::<ByteArrayType>()
        .write_batch(&ids, Some(&ones), None)
        .unwrap();
    column.close().unwrap();
    let mut column = group.next_column().unwrap().unwrap();
    column
        .typed::<Int64Type>()
        .write_batch(&labels, Some(&ones), None)
        .unwrap();
    column.close().unwrap();
    let (v, d, r) = nested_levels(&vertices);
    let mut column = group.next_column().unwrap().unwrap();
    column
        .typed::<FloatType>()
        .write_batch(&v, Some(&d), Some(&r))
        .unwrap();
    column.close().unwrap();
    let (v, d, r) = nested_levels(&faces);
    let mut column = group.next_column().unwrap().unwrap();
    column
        .typed::<Int64Type>()
        .write_batch(&v, Some(&d), Some(&r))
        .unwrap();
    column.close().unwrap();
    group.close().unwrap();
    writer.close().unwrap();
}

/// An axis-aligned box `[x0, x1] x [y0, y1] x [z0, z1]`, 12 triangles.
pub fn cuboid(lo: [f64; 3], hi: [f64; 3]) -> (Vec<[f64; 3]>, Vec<[usize; 3]>) {
    let v: Vec<[f64; 3]> = (0..8)
        .map(|k| {
            [
                if k & 1 == 0 { lo[0] } else { hi[0] },
                if k & 2 == 0 { lo[1] } else { hi[1] },
                if k & 4 == 0 { lo[2] } else { hi[2] },
            ]
        })
        .collect();
    let quads = [
        [0, 1, 3, 2],
        [4, 6, 7, 5],
        [0, 4, 5, 1],
        [2, 3, 7, 6],
        [0, 2, 6, 4],
        [1, 5, 7, 3],
    ];
    let t = quads
        .iter()
        .flat_map(|q| [[q[0], q[1], q[2]], [q[0], q[2], q[3]]])
        .collect();
    (v, t)
}
