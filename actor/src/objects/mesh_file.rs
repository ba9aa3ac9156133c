//! Meshes from files: Wavefront OBJ (`tobj`), STL, binary or ASCII (`stl_io`), and PLY
//! (`ply-rs`), in metres, as parry3d triangle meshes. Every mesh is checked before use: at least
//! one triangle, every vertex finite, every index in range.

use super::ObjectError;
use parry3d::math::Vector;
use parry3d::shape::TriMesh;
use std::path::Path;

/// `path`'s extension, lower case.
fn extension(path: &Path) -> String {
    path.extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase)
        .unwrap_or_default()
}

/// Whether `path` names a mesh file [`read`] reads.
pub fn is_mesh_file(path: &Path) -> bool {
    matches!(extension(path).as_str(), "obj" | "stl" | "ply")
}

/// The mesh in `path`, by its extension (`.obj`, `.stl`, `.ply`, any case).
pub fn read(path: &Path) -> Result<TriMesh, ObjectError> {
    let ext = extension(path);
    let bad = |message: String| ObjectError::Mesh {
        origin: path.display().to_string(),
        message,
    };
    let (vertices, triangles) = match ext.as_str() {
        "obj" => read_obj(path).map_err(bad)?,
        "stl" => read_stl(path).map_err(bad)?,
        "ply" => read_ply(path).map_err(bad)?,
        other => {
            return Err(bad(format!(
                "unknown mesh format `.{other}` (OBJ, STL or PLY)"
            )))
        }
    };
    from_parts(&path.display().to_string(), vertices, triangles)
}

/// A checked mesh from vertex coordinates and triangles; `source` names it in errors (a file,
/// or a dataset file and row).
pub fn from_parts(
    source: &str,
    vertices: Vec<[f64; 3]>,
    triangles: Vec<[i64; 3]>,
) -> Result<TriMesh, ObjectError> {
    let bad = |message: String| ObjectError::Mesh {
        origin: source.to_owned(),
        message,
    };
    if triangles.is_empty() {
        return Err(bad("the mesh has no triangles".into()));
    }
    if let Some((i, v)) = vertices
        .iter()
        .enumerate()
        .find(|(_, v)| v.iter().any(|c| !c.is_finite()))
    {
        return Err(bad(format!("vertex {i} is not finite: {v:?}")));
    }
    let n = vertices.len() as i64;
    if let Some((i, t)) = triangles
        .iter()
        .enumerate()
        .find(|(_, t)| t.iter().any(|&k| k < 0 || k >= n))
    {
        return Err(bad(format!(
            "triangle {i} {t:?} names a vertex outside 0..{n}"
        )));
    }
    let vertices = vertices
        .into_iter()
        .map(|[x, y, z]| Vector::new(x as f32, y as f32, z as f32))
        .collect();
    let indices = triangles.into_iter().map(|t| t.map(|k| k as u32)).collect();
    TriMesh::new(vertices, indices).map_err(|e| bad(format!("{e:?}")))
}

type Parts = (Vec<[f64; 3]>, Vec<[i64; 3]>);

fn read_obj(path: &Path) -> Result<Parts, String> {
    let options = tobj::LoadOptions {
        triangulate: true,
        single_index: true,
        ..Default::default()
    };
    let (models, _) = tobj::load_obj(path, &options).map_err(|e| e.to_string())?;
    let mut vertices = Vec::new();
    let mut triangles = Vec::new();
    for model in models {
        let base = vertices.len() as i64;
        let m = model.mesh;
        vertices.extend(
            m.positions
                .chunks_exact(3)
                .map(|p| [f64::from(p[0]), f64::from(p[1]), f64::from(p[2])]),
        );
        triangles.extend(
            m.indices
                .chunks_exact(3)
                .map(|t| [0, 1, 2].map(|k| base + i64::from(t[k]))),
        );
    }
    Ok((vertices, triangles))
}

fn read_stl(path: &Path) -> Result<Parts, String> {
    let mut file = std::fs::File::open(path).map_err(|e| e.to_string())?;
    let mesh = stl_io::read_stl(&mut file).map_err(|e| e.to_string())?;
    let vertices = mesh
        .vertices
        .iter()
        .map(|v| [f64::from(v[0]), f64::from(v[1]), f64::from(v[2])])
        .collect();
    let triangles = mesh
        .faces
        .iter()
        .map(|f| f.vertices.map(|k| k as i64))
        .collect();
    Ok((vertices, triangles))
}

fn read_ply(path: &Path) -> Result<Parts, String> {
    use ply_rs::ply::Property;
    let file = std::fs::File::open(path).map_err(|e| e.to_string())?;
    let mut reader = std::io::BufReader::new(file);
    let parser = ply_rs::parser::Parser::<ply_rs::ply::DefaultElement>::new();
    let ply = parser.read_ply(&mut reader).map_err(|e| e.to_string())?;
    let scalar = |p: Option<&Property>| -> Option<f64> {
        Some(match p? {
            Property::Float(v) => f64::from(*v),
            Property::Double(v) => *v,
            Property::Int(v) => f64::from(*v),
            Property::UInt(v) => f64::from(*v),
            Property::Short(v) => f64::from(*v),
            Property::UShort(v) => f64::from(*v),
            Property::Char(v) => f64::from(*v),
            Property::UChar(v) => f64::from(*v),
            _ => return None,
        })
    };
    let list = |p: Option<&Property>| -> Option<Vec<i64>> {
        Some(match p? {
            Property::ListInt(v) => v.iter().map(|&k| i64::from(k)).collect(),
            Property::ListUInt(v) => v.iter().map(|&k| i64::from(k)).collect(),
            Property::ListShort(v) => v.iter().map(|&k| i64::from(k)).collect(),
            Property::ListUShort(v) => v.iter().map(|&k| i64::from(k)).collect(),
            Property::ListChar(v) => v.iter().map(|&k| i64::from(k)).collect(),
            Property::ListUChar(v) => v.iter().map(|&k| i64::from(k)).collect(),
            _ => return None,
        })
    };
    let mut vertices = Vec::new();
    for (i, v) in ply.payload.get("vertex").into_iter().flatten().enumerate() {
        let c = ["x", "y", "z"].map(|k| scalar(v.get(k)));
        let [Some(x), Some(y), Some(z)] = c else {
            return Err(format!("vertex {i} lacks a numeric x, y or z"));
        };
        vertices.push([x, y, z]);
    }
    let mut triangles = Vec::new();
    for (i, f) in ply.payload.get("face").into_iter().flatten().enumerate() {
        let indices = list(f.get("vertex_indices"))
            .or_else(|| list(f.get("vertex_index")))
            .ok_or_else(|| format!("face {i} lacks vertex_indices"))?;
        if indices.len() < 3 {
            return Err(format!("face {i} has {} vertices", indices.len()));
        }
        // A polygon as a fan of triangles.
        for k in 1..indices.len() - 1 {
            triangles.push([indices[0], indices[k], indices[k + 1]]);
        }
    }
    Ok((vertices, triangles))
}
