//! Baking a mesh into the height field the touch model reads: its top envelope
//! `max z(x, y)` on a regular grid, by rasterizing the triangles (a z-buffer that keeps the
//! highest surface), once per object.
//!
//! The sensor never rotates in the tactile tasks, so it only ever meets a mesh's top envelope
//! (`docs/reference/official-implementation.md`, "Objects of the tactile tasks"): the baked
//! field is exact up to its grid. Each triangle visits only the grid samples inside its own xy
//! bounding box; a ray per sample (parry3d's `cast_local_ray` on the whole mesh, with its BVH)
//! gives the same field and is the tests' reference. Measured with `tap bench env --objects`
//! (release build, 2-core EPYC) on 500 meshes of MNIST digits as height-field surfaces, 6,266
//! triangles each, at 0.3 mm: 0.36 ms per object by the rasterizer, 6.3 ms by a ray per
//! sample; the meshes, their bounding boxes and the reference rays stay parry3d's.

use crate::sensor::touch::HeightField;
use parry3d::shape::TriMesh;

/// The grid a mesh bakes onto: `nx x ny` samples `spacing` apart, centred on the mesh's own xy
/// origin (so the field's pose is the mesh's), one sample past the mesh on every side; `cx, cy`
/// is the origin's sample.
struct Grid {
    nx: usize,
    ny: usize,
    cx: f64,
    cy: f64,
}

impl Grid {
    fn of(mesh: &TriMesh, spacing: f64) -> Self {
        let aabb = mesh.local_aabb();
        let hx = f64::from(aabb.mins.x.abs().max(aabb.maxs.x.abs()));
        let hy = f64::from(aabb.mins.y.abs().max(aabb.maxs.y.abs()));
        let count = |h: f64| 2 * ((h / spacing).ceil() as usize + 1) + 1;
        let (nx, ny) = (count(hx), count(hy));
        Self {
            nx,
            ny,
            cx: (nx as f64 - 1.0) * 0.5,
            cy: (ny as f64 - 1.0) * 0.5,
        }
    }

    fn field(&self, spacing: f64, heights: Vec<f32>) -> HeightField {
        HeightField {
            nx: self.nx,
            ny: self.ny,
            spacing,
            heights,
        }
    }
}

/// The top envelope of `mesh` (lifted so that its lowest point is at z = 0), sampled every
/// `spacing` metres on the mesh's [`Grid`]; samples outside the mesh's shadow are 0 (the plate).
pub fn top_envelope(mesh: &TriMesh, spacing: f64) -> HeightField {
    let grid = Grid::of(mesh, spacing);
    let z0 = mesh.local_aabb().mins.z;
    let mut heights = vec![0f32; grid.nx * grid.ny];
    let vertices = mesh.vertices();
    for tri in mesh.indices() {
        let [a, b, c] = tri.map(|i| {
            let v = vertices[i as usize];
            [
                f64::from(v.x) / spacing + grid.cx,
                f64::from(v.y) / spacing + grid.cy,
                f64::from(v.z - z0),
            ]
        });
        rasterize(&mut heights, grid.nx, grid.ny, a, b, c);
    }
    grid.field(spacing, heights)
}

/// Raises `heights` to the triangle `a, b, c` (grid units in x and y, metres in z) at every
/// sample it covers, edges included.
fn rasterize(heights: &mut [f32], nx: usize, ny: usize, a: [f64; 3], b: [f64; 3], c: [f64; 3]) {
    let area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]);
    // A face seen edge-on from above (a wall) adds nothing its neighbours do not.
    if area.abs() < 1e-12 {
        return;
    }
    let lo = |i: usize| a[i].min(b[i]).min(c[i]).ceil().max(0.0) as usize;
    let hi = |i: usize, n: usize| (a[i].max(b[i]).max(c[i]).floor()).min(n as f64 - 1.0);
    let (x1, y1) = (hi(0, nx), hi(1, ny));
    if x1 < 0.0 || y1 < 0.0 {
        return;
    }
    // Barycentric weights within a relative tolerance, so samples on a shared edge are covered
    // by both faces and none falls between them.
    let eps = -1e-9;
    for j in lo(1)..=y1 as usize {
        let y = j as f64;
        for i in lo(0)..=x1 as usize {
            let x = i as f64;
            let wa = ((b[0] - x) * (c[1] - y) - (b[1] - y) * (c[0] - x)) / area;
            let wb = ((c[0] - x) * (a[1] - y) - (c[1] - y) * (a[0] - x)) / area;
            let wc = 1.0 - wa - wb;
            if wa < eps || wb < eps || wc < eps {
                continue;
            }
            let z = (wa * a[2] + wb * b[2] + wc * c[2]) as f32;
            let h = &mut heights[j * nx + i];
            if z > *h {
                *h = z;
            }
        }
    }
}

/// The same envelope by casting one ray straight down per sample: slow, and the reference the
/// rasterizer is tested against.
pub fn top_envelope_by_rays(mesh: &TriMesh, spacing: f64) -> HeightField {
    use parry3d::math::Vector;
    use parry3d::query::{Ray, RayCast};
    let grid = Grid::of(mesh, spacing);
    let aabb = mesh.local_aabb();
    let top = aabb.maxs.z + 1.0;
    let mut heights = Vec::with_capacity(grid.nx * grid.ny);
    for j in 0..grid.ny {
        for i in 0..grid.nx {
            let (x, y) = (
                (i as f64 - grid.cx) * spacing,
                (j as f64 - grid.cy) * spacing,
            );
            let ray = Ray::new(
                Vector::new(x as f32, y as f32, top),
                Vector::new(0.0, 0.0, -1.0),
            );
            heights.push(
                mesh.cast_local_ray(&ray, f32::MAX, true)
                    .map_or(0.0, |t| (top - t - aabb.mins.z).max(0.0)),
            );
        }
    }
    grid.field(spacing, heights)
}
