//! The objects of the tactile tasks when a user has them as meshes: a folder or manifest of
//! mesh files (OBJ, STL, PLY) with labels, read once per process, each mesh baked on first use
//! into the height field the touch model reads ([`bake`]), the baked fields kept in a cache of
//! bounded size.
//!
//! Placement follows the reference (`docs/reference/official-implementation.md`, "Objects of
//! the tactile tasks"): a mesh keeps its own origin and scale (metres), is lifted so that its
//! lowest point is at z = 0, and is then turned in yaw and moved in xy by the task (TactileMNIST,
//! Toolbox) or left where its coordinates put it (Starstruck's scenes).
//!
//! A manifest is CSV with the header `file,label,split`: a mesh file (relative to the
//! manifest's folder), its label, and the split it belongs to (`train`, `test`, `holdout`; empty:
//! every split). `task.objects.source` names a manifest, a folder holding `manifest.csv`, or one
//! mesh file (one object, label 0, in every split: Toolbox's wrench), or a folder of a Hugging
//! Face dataset's parquet files ([`dataset`]: the reference's `tactile-mnist-mnist3d`,
//! `tactile-mnist-starstruck` and `tactile-mnist-wrench`). Every row is checked when the set
//! loads; one bad row is one error naming the file and the row, and nothing is used.

pub mod bake;
pub mod dataset;
pub mod mesh_file;

use crate::sensor::touch::HeightField;
use parry3d::shape::TriMesh;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, OnceLock};

/// Where a task's objects come from (`[task.objects]`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObjectsConfig {
    /// A manifest, a folder with `manifest.csv`, or one mesh file; none: the task's procedural
    /// objects.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source: Option<PathBuf>,
    /// The memory the baked height fields may take in one process (MB).
    #[serde(default = "default_cache_mb")]
    pub cache_mb: u64,
    /// The split evaluation episodes draw from: `test` (the reference's evaluation split) or
    /// `holdout`.
    #[serde(default = "default_eval_split")]
    pub eval_split: String,
    /// Procedural TactileMNIST digits: the glyph's larger side (mm).
    #[serde(default = "default_glyph_mm")]
    pub digit_glyph_mm: f64,
    /// Procedural TactileMNIST digits: the stroke's width (mm).
    #[serde(default = "default_stroke_width_mm")]
    pub digit_stroke_width_mm: f64,
    /// Procedural TactileMNIST digits: the stroke's height at its ridge (mm).
    #[serde(default = "default_stroke_height_mm")]
    pub digit_stroke_height_mm: f64,
}

fn default_glyph_mm() -> f64 {
    crate::env::tactile_mnist::DIGIT_GLYPH_M * 1e3
}

fn default_stroke_width_mm() -> f64 {
    crate::env::tactile_mnist::DIGIT_STROKE_WIDTH_M * 1e3
}

fn default_stroke_height_mm() -> f64 {
    f64::from(crate::env::tactile_mnist::DIGIT_HEIGHT_M) * 1e3
}

fn default_cache_mb() -> u64 {
    1024
}

fn default_eval_split() -> String {
    "test".into()
}

impl ObjectsConfig {
    /// The procedural objects (no source), default cache and splits.
    pub fn procedural() -> Self {
        Self {
            source: None,
            cache_mb: default_cache_mb(),
            eval_split: default_eval_split(),
            digit_glyph_mm: default_glyph_mm(),
            digit_stroke_width_mm: default_stroke_width_mm(),
            digit_stroke_height_mm: default_stroke_height_mm(),
        }
    }

    /// Objects from `source`.
    pub fn from_source(source: impl Into<PathBuf>) -> Self {
        Self {
            source: Some(source.into()),
            ..Self::procedural()
        }
    }
}

/// Reads `task.objects` as either a path (`objects = "DIR"`, the source alone) or a table
/// (`[task.objects]`), so that a misspelt field of the table is still named in the error.
pub fn deserialize_objects<'de, D: serde::Deserializer<'de>>(
    deserializer: D,
) -> Result<ObjectsConfig, D::Error> {
    struct PathOrTable;
    impl<'de> serde::de::Visitor<'de> for PathOrTable {
        type Value = ObjectsConfig;
        fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
            f.write_str("a path or a table of `source`, `cache_mb`, `eval_split` and `digit_*`")
        }
        fn visit_str<E: serde::de::Error>(self, path: &str) -> Result<ObjectsConfig, E> {
            Ok(ObjectsConfig::from_source(path))
        }
        fn visit_map<M: serde::de::MapAccess<'de>>(
            self,
            map: M,
        ) -> Result<ObjectsConfig, M::Error> {
            ObjectsConfig::deserialize(serde::de::value::MapAccessDeserializer::new(map))
        }
    }
    deserializer.deserialize_any(PathOrTable)
}

/// Why a set of objects could not be loaded; each names the file, and the row where there is
/// one.
#[derive(Debug, thiserror::Error)]
pub enum ObjectError {
    /// A file could not be read.
    #[error("reading {}: {message}", path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// A manifest row is malformed or names a bad object.
    #[error("{}, row {row}: {message}", path.display())]
    Row {
        /// The manifest.
        path: PathBuf,
        /// The 1-based data row (the header is row 0).
        row: usize,
        /// What is wrong.
        message: String,
    },
    /// A mesh cannot be used (no triangles, a vertex that is not finite, an index out of range,
    /// or a file that does not parse).
    #[error("mesh {origin}: {message}")]
    Mesh {
        /// The file (or dataset row) it came from.
        origin: String,
        /// What is wrong.
        message: String,
    },
    /// The source holds no object of the split asked for.
    #[error("{}: no object in split `{split}`", path.display())]
    EmptySplit {
        /// The source.
        path: PathBuf,
        /// The split.
        split: String,
    },
    /// `eval_split` names no split.
    #[error("task.objects.eval_split: `{0}` is not `test` or `holdout`")]
    EvalSplit(String),
}

/// One object: where it came from, its label, its mesh.
pub struct Object {
    /// The mesh file (or dataset row) it came from.
    pub name: String,
    /// Its label.
    pub label: u32,
    mesh: TriMesh,
}

impl Object {
    /// The mesh, as read (before the bake lifts it to z = 0).
    pub fn mesh(&self) -> &TriMesh {
        &self.mesh
    }
}

/// What a task requires of every object, checked when the set loads.
#[derive(Clone, Copy, Debug)]
pub struct Limits {
    /// Labels must be below this.
    pub classes: u32,
    /// The plate side (m): every object must fit inside it with `margin` on each side.
    pub cell: f64,
    /// The margin (m).
    pub margin: f64,
    /// Grid spacing of the baked fields (m).
    pub spacing: f64,
    /// Whether objects stand where their mesh's own coordinates put them (Starstruck's scenes,
    /// which the reference places unturned at the plate's centre): then the mesh itself, not
    /// only its size, must lie inside the plate less the margin.
    pub at_origin: bool,
}

/// The objects of one split of a source, and the cache of their baked fields.
pub struct ObjectSet {
    /// The objects, in manifest order.
    pub objects: Vec<Object>,
    spacing: f64,
    cache: Mutex<FieldCache>,
}

impl ObjectSet {
    /// Objects in the set.
    pub fn len(&self) -> usize {
        self.objects.len()
    }

    /// Whether the set is empty (a loaded set never is).
    pub fn is_empty(&self) -> bool {
        self.objects.is_empty()
    }

    /// The baked height field of object `i`, from the cache or baked now.
    pub fn field(&self, i: usize) -> Arc<HeightField> {
        if let Ok(mut cache) = self.cache.lock() {
            if let Some(f) = cache.get(i) {
                return f;
            }
        }
        let field = Arc::new(bake::top_envelope(&self.objects[i].mesh, self.spacing));
        if let Ok(mut cache) = self.cache.lock() {
            cache.insert(i, field.clone());
        }
        field
    }

    /// Cache hits and misses so far, and the bytes the cached fields take.
    pub fn cache_stats(&self) -> (u64, u64, usize) {
        self.cache
            .lock()
            .map_or((0, 0, 0), |c| (c.hits, c.misses, c.bytes))
    }
}

/// Baked fields by object index, least recently used dropped first beyond `budget` bytes.
struct FieldCache {
    fields: HashMap<usize, (Arc<HeightField>, u64)>,
    clock: u64,
    bytes: usize,
    budget: usize,
    hits: u64,
    misses: u64,
}

impl FieldCache {
    fn new(budget: usize) -> Self {
        Self {
            fields: HashMap::new(),
            clock: 0,
            bytes: 0,
            budget,
            hits: 0,
            misses: 0,
        }
    }

    fn get(&mut self, i: usize) -> Option<Arc<HeightField>> {
        self.clock += 1;
        let now = self.clock;
        match self.fields.get_mut(&i) {
            Some((f, used)) => {
                *used = now;
                self.hits += 1;
                Some(f.clone())
            }
            None => {
                self.misses += 1;
                None
            }
        }
    }

    fn insert(&mut self, i: usize, field: Arc<HeightField>) {
        let size = field_bytes(&field);
        while self.bytes + size > self.budget && !self.fields.is_empty() {
            let oldest = self
                .fields
                .iter()
                .min_by_key(|(_, (_, used))| *used)
                .map(|(k, _)| *k);
            if let Some((f, _)) = oldest.and_then(|k| self.fields.remove(&k)) {
                self.bytes -= field_bytes(&f);
            }
        }
        if size <= self.budget {
            self.clock += 1;
            self.bytes += size;
            self.fields.insert(i, (field, self.clock));
        }
    }
}

/// The memory a baked field takes (its samples).
pub fn field_bytes(field: &HeightField) -> usize {
    field.heights.len() * std::mem::size_of::<f32>()
}

/// The objects of `split` (`train`, `test`, `holdout`) from `config.source`, loaded once per
/// process and shared by every environment that asks for the same source, split and limits.
pub fn shared_set(
    config: &ObjectsConfig,
    split: &str,
    limits: Limits,
) -> Result<Arc<ObjectSet>, ObjectError> {
    type Key = (PathBuf, String, u64, (u32, [u64; 3], bool));
    static SETS: OnceLock<Mutex<HashMap<Key, Arc<ObjectSet>>>> = OnceLock::new();
    let source = config.source.clone().unwrap_or_default();
    // Every limit is part of the key: the same source under another task's limits (its
    // classes, plate or bake grid) is another set.
    let key = (
        source.clone(),
        split.to_owned(),
        config.cache_mb,
        (
            limits.classes,
            [limits.cell, limits.margin, limits.spacing].map(f64::to_bits),
            limits.at_origin,
        ),
    );
    let sets = SETS.get_or_init(Default::default);
    if let Some(set) = sets.lock().ok().and_then(|s| s.get(&key).cloned()) {
        return Ok(set);
    }
    let objects = load(&source, split, limits)?;
    let set = Arc::new(ObjectSet {
        objects,
        spacing: limits.spacing,
        cache: Mutex::new(FieldCache::new((config.cache_mb as usize) << 20)),
    });
    if let Ok(mut sets) = sets.lock() {
        sets.insert(key, set.clone());
    }
    Ok(set)
}

/// The split `eval_split` names, checked.
pub fn eval_split(config: &ObjectsConfig) -> Result<&str, ObjectError> {
    match config.eval_split.as_str() {
        s @ ("test" | "holdout") => Ok(s),
        other => Err(ObjectError::EvalSplit(other.to_owned())),
    }
}

/// One manifest row.
#[derive(Deserialize)]
struct Row {
    file: String,
    label: i64,
    #[serde(default)]
    split: Option<String>,
}

/// Reads every object of `split` from `source` (see the module doc), checking each.
pub fn load(source: &Path, split: &str, limits: Limits) -> Result<Vec<Object>, ObjectError> {
    let objects = if source.is_dir() {
        let parquet = dataset::parquet_files(source);
        if parquet.is_empty() {
            load_manifest(&source.join("manifest.csv"), split, limits)?
        } else {
            load_dataset(&parquet, split, limits)?
        }
    } else if mesh_file::is_mesh_file(source) {
        let mesh = mesh_file::read(source)?;
        let name = source.display().to_string();
        check_fits(&mesh, limits).map_err(|message| ObjectError::Mesh {
            origin: name.clone(),
            message,
        })?;
        vec![Object {
            name,
            label: 0,
            mesh,
        }]
    } else {
        load_manifest(source, split, limits)?
    };
    if objects.is_empty() {
        return Err(ObjectError::EmptySplit {
            path: source.to_owned(),
            split: split.to_owned(),
        });
    }
    Ok(objects)
}

/// The objects of `split` from a dataset's parquet files (see [`dataset`]).
fn load_dataset(
    files: &[PathBuf],
    split: &str,
    limits: Limits,
) -> Result<Vec<Object>, ObjectError> {
    let mut objects = Vec::new();
    for file in files.iter().filter(|f| dataset::holds_split(f, split)) {
        for (i, row) in dataset::read(file)?.into_iter().enumerate() {
            let row_error = |message: String| ObjectError::Row {
                path: file.clone(),
                row: i + 1,
                message,
            };
            let label = check_label(row.label, limits).map_err(row_error)?;
            check_fits(&row.mesh, limits).map_err(row_error)?;
            objects.push(Object {
                name: row.name,
                label,
                mesh: row.mesh,
            });
        }
    }
    Ok(objects)
}

fn load_manifest(path: &Path, split: &str, limits: Limits) -> Result<Vec<Object>, ObjectError> {
    let text = std::fs::read_to_string(path).map_err(|e| ObjectError::Read {
        path: path.to_owned(),
        message: e.to_string(),
    })?;
    let folder = path.parent().unwrap_or(Path::new("."));
    let mut objects = Vec::new();
    let mut reader = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .from_reader(text.as_bytes());
    for (i, row) in reader.deserialize::<Row>().enumerate() {
        let row_error = |message: String| ObjectError::Row {
            path: path.to_owned(),
            row: i + 1,
            message,
        };
        let row = row.map_err(|e| row_error(e.to_string()))?;
        let row_split = row.split.as_deref().unwrap_or("");
        if !matches!(row_split, "" | "train" | "test" | "holdout") {
            return Err(row_error(format!(
                "split `{row_split}` is not train, test, holdout or empty"
            )));
        }
        let label = check_label(row.label, limits).map_err(row_error)?;
        let file = folder.join(&row.file);
        // Every row is read and checked, whatever its split, so a bad row fails every run.
        let mesh = mesh_file::read(&file).map_err(|e| row_error(e.to_string()))?;
        check_fits(&mesh, limits).map_err(|m| row_error(format!("{}: {m}", file.display())))?;
        if row_split.is_empty() || row_split == split {
            objects.push(Object {
                name: file.display().to_string(),
                label,
                mesh,
            });
        }
    }
    Ok(objects)
}

/// `label` as a class of the task, if it is one.
fn check_label(label: i64, limits: Limits) -> Result<u32, String> {
    match u32::try_from(label) {
        Ok(l) if l < limits.classes => Ok(l),
        _ => Err(format!(
            "label {label} is outside 0..{}",
            limits.classes.saturating_sub(1)
        )),
    }
}

/// Whether `mesh`, unturned, fits on the plate with the margin on every side; for objects
/// placed at their own origin, whether it lies there (which implies that it fits).
fn check_fits(mesh: &TriMesh, limits: Limits) -> Result<(), String> {
    let aabb = mesh.local_aabb();
    if limits.at_origin {
        let reach = [aabb.mins.x, aabb.maxs.x, aabb.mins.y, aabb.maxs.y]
            .iter()
            .map(|v| f64::from(v.abs()))
            .fold(0.0, f64::max);
        let room = limits.cell / 2.0 - limits.margin;
        if reach > room + 1e-9 {
            return Err(format!(
                "the object reaches {:.1} mm from the centre of the {:.0} mm plate, where it \
                 stands; it must stay within {:.1} mm",
                reach * 1e3,
                limits.cell * 1e3,
                room * 1e3,
            ));
        }
        return Ok(());
    }
    let size = [
        f64::from(aabb.maxs.x - aabb.mins.x),
        f64::from(aabb.maxs.y - aabb.mins.y),
    ];
    let room = limits.cell - 2.0 * limits.margin;
    if size[0] > room + 1e-9 || size[1] > room + 1e-9 {
        return Err(format!(
            "the object is {:.1} x {:.1} mm, larger than the {:.0} mm plate allows ({:.0} mm \
             with its {:.0} mm margins)",
            size[0] * 1e3,
            size[1] * 1e3,
            limits.cell * 1e3,
            room * 1e3,
            limits.margin * 1e3
        ));
    }
    Ok(())
}
