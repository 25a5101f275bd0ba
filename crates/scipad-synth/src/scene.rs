//! The driving scene of one drive: a ground plane with a road that follows the camera
//! path, building facades on both sides, parked and moving cars, and the sky.
//!
//! Geometry is a plane plus oriented boxes; it is laid out along the drive's own camera
//! path, so real KITTI trajectories (with their turns) get a road under them too.
//! The path frame: arc length `s` along the path and a signed lateral offset `l` (metres,
//! positive to the right of the direction of travel). Road layout across `l`:
//! `[-10, -7.5]` sidewalk, `[-7.5, -5.25]` parking (cars at -6.4), `[-5.25, -1.75]` the
//! oncoming lane (moving cars at -3.5), `[-1.75, 1.75]` the camera's lane, `[1.75, 4]`
//! parking (cars at 2.9), `[4, 6.5]` sidewalk; buildings beyond, then open terrain.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::math::{lerp, smoothstep, Pose, Vec3};
use crate::noise::{fbm, fbm_faded, mix64};
use crate::Texture;

/// Camera height above the road (KITTI: 1.65 m).
pub const CAMERA_HEIGHT: f64 = 1.65;
const ROAD_LEFT: f64 = -7.5;
const ROAD_RIGHT: f64 = 4.0;
const WALK_LEFT: f64 = -10.0;
const WALK_RIGHT: f64 = 6.5;
const LANE_DIVIDER: f64 = -1.75;
const EDGE_LINES: [f64; 2] = [1.8, -5.3];
const MOVING_LANE: f64 = -3.5;
const PARKING: [f64; 2] = [2.9, -6.4];
/// Path extension before the first and after the last camera position (metres).
const PATH_BEFORE: f64 = 30.0;
const PATH_AFTER: f64 = 120.0;
const PATH_SPACING: f64 = 1.0;
/// Path samples are registered in every grid cell within this distance.
const MAP_RADIUS: f64 = 14.0;
const CELL: f64 = 4.0;

/// Semantic classes written to the label PNGs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum Class {
    Sky = 0,
    Road = 1,
    LaneMarking = 2,
    Sidewalk = 3,
    Terrain = 4,
    Building = 5,
    Car = 6,
}

/// What a box is made of; picks the texture.
#[derive(Clone, Copy, Debug)]
pub enum Material {
    Building { albedo: [f64; 3], seed: u64 },
    CarBody { albedo: [f64; 3], seed: u64 },
    CarCabin { albedo: [f64; 3], seed: u64 },
}

/// An oriented box. `axes[0]` runs along the object's length, `axes[1]` points up,
/// `axes[2]` to its right; `half` are the half extents along them.
#[derive(Clone, Copy, Debug)]
pub struct Obb {
    pub centre: Vec3,
    pub axes: [Vec3; 3],
    pub half: [f64; 3],
    pub material: Material,
    pub moving: bool,
}

impl Obb {
    pub fn radius(&self) -> f64 {
        Vec3(self.half[0], self.half[1], self.half[2]).norm()
    }

    /// Entry distance along `o + t d` (t > 1e-6), the face axis and the outward normal.
    fn intersect(&self, o: Vec3, d: Vec3, t_max: f64) -> Option<(f64, usize, Vec3)> {
        let rel = o - self.centre;
        let mut t0 = 1e-6_f64;
        let mut t1 = t_max;
        let mut axis = usize::MAX;
        let mut sign = 0.0;
        for i in 0..3 {
            let a = self.axes[i];
            let oi = rel.dot(a);
            let di = d.dot(a);
            if di.abs() < 1e-15 {
                if oi.abs() > self.half[i] {
                    return None;
                }
                continue;
            }
            let inv = 1.0 / di;
            let (mut ta, mut tb) = ((-self.half[i] - oi) * inv, (self.half[i] - oi) * inv);
            if ta > tb {
                std::mem::swap(&mut ta, &mut tb);
            }
            if ta > t0 {
                t0 = ta;
                axis = i;
                sign = -di.signum();
            }
            t1 = t1.min(tb);
            if t0 > t1 {
                return None;
            }
        }
        // axis == MAX: the origin is inside the box; treat insides as invisible.
        (axis != usize::MAX).then(|| (t0, axis, self.axes[axis] * sign))
    }
}

/// A car that drives along the path: arc length `s0 + direction * speed * time`.
#[derive(Clone, Copy, Debug)]
struct Mover {
    s0: f64,
    speed: f64,
    direction: f64,
    body: [f64; 3],
    seed: u64,
}

/// The camera path sampled every metre of arc length, in 2-D ground coordinates, with a
/// grid for nearest-sample queries.
struct PathMap {
    pts: Vec<(f64, f64)>,
    tangents: Vec<(f64, f64)>,
    s: Vec<f64>,
    origin: (f64, f64),
    dims: (usize, usize),
    cells: Vec<Vec<u32>>,
}

impl PathMap {
    fn new(poly: &[(f64, f64)]) -> PathMap {
        // Resample by arc length (zero-length steps of a stopped car are skipped).
        let mut pts = vec![poly[0]];
        let mut carry = 0.0;
        for w in poly.windows(2) {
            let (a, b) = (w[0], w[1]);
            let len = ((b.0 - a.0).powi(2) + (b.1 - a.1).powi(2)).sqrt();
            if len < 1e-9 {
                continue;
            }
            let mut u = PATH_SPACING - carry;
            while u <= len {
                pts.push((lerp(a.0, b.0, u / len), lerp(a.1, b.1, u / len)));
                u += PATH_SPACING;
            }
            carry = len - (u - PATH_SPACING);
        }
        let n = pts.len();
        let s: Vec<f64> = (0..n).map(|i| i as f64 * PATH_SPACING).collect();
        let tangents = (0..n)
            .map(|i| {
                let (a, b) = (pts[i.saturating_sub(1)], pts[(i + 1).min(n - 1)]);
                let (dx, dz) = (b.0 - a.0, b.1 - a.1);
                let len = (dx * dx + dz * dz).sqrt().max(1e-12);
                (dx / len, dz / len)
            })
            .collect();
        let (mut lo, mut hi) = ((f64::MAX, f64::MAX), (f64::MIN, f64::MIN));
        for p in &pts {
            lo = (lo.0.min(p.0), lo.1.min(p.1));
            hi = (hi.0.max(p.0), hi.1.max(p.1));
        }
        let origin = (lo.0 - MAP_RADIUS - CELL, lo.1 - MAP_RADIUS - CELL);
        let dims = (
            ((hi.0 - origin.0 + MAP_RADIUS + CELL) / CELL).ceil() as usize + 1,
            ((hi.1 - origin.1 + MAP_RADIUS + CELL) / CELL).ceil() as usize + 1,
        );
        let mut cells = vec![Vec::new(); dims.0 * dims.1];
        for (k, p) in pts.iter().enumerate() {
            let (c0, c1) = (
                ((p.0 - MAP_RADIUS - origin.0) / CELL).floor() as usize,
                ((p.1 - MAP_RADIUS - origin.1) / CELL).floor() as usize,
            );
            let (d0, d1) = (
                ((p.0 + MAP_RADIUS - origin.0) / CELL).floor() as usize,
                ((p.1 + MAP_RADIUS - origin.1) / CELL).floor() as usize,
            );
            for cx in c0..=d0.min(dims.0 - 1) {
                for cz in c1..=d1.min(dims.1 - 1) {
                    cells[cx * dims.1 + cz].push(k as u32);
                }
            }
        }
        PathMap {
            pts,
            tangents,
            s,
            origin,
            dims,
            cells,
        }
    }

    /// `(s, l)` of a ground point within `MAP_RADIUS` of the path.
    fn query(&self, a: f64, b: f64) -> Option<(f64, f64)> {
        let cx = ((a - self.origin.0) / CELL).floor();
        let cz = ((b - self.origin.1) / CELL).floor();
        if cx < 0.0 || cz < 0.0 || cx as usize >= self.dims.0 || cz as usize >= self.dims.1 {
            return None;
        }
        let cell = &self.cells[cx as usize * self.dims.1 + cz as usize];
        let mut best = (f64::MAX, 0usize);
        for &k in cell {
            let p = self.pts[k as usize];
            let d2 = (a - p.0).powi(2) + (b - p.1).powi(2);
            if d2 < best.0 {
                best = (d2, k as usize);
            }
        }
        if best.0 > MAP_RADIUS * MAP_RADIUS {
            return None;
        }
        let k = best.1;
        let (p, t) = (self.pts[k], self.tangents[k]);
        let (dx, dz) = (a - p.0, b - p.1);
        // Right of travel direction (tx, tz) is (tz, -tx) with x right and z forward.
        Some((self.s[k] + dx * t.0 + dz * t.1, dx * t.1 - dz * t.0))
    }

    /// Position and unit tangent at arc length `s` (clamped to the sampled range).
    fn at(&self, s: f64) -> ((f64, f64), (f64, f64)) {
        let n = self.pts.len();
        let f = (s / PATH_SPACING).clamp(0.0, (n - 1) as f64);
        let i = (f.floor() as usize).min(n.saturating_sub(2));
        let u = (f - i as f64).clamp(0.0, 1.0);
        let j = (i + 1).min(n - 1);
        let p = (
            lerp(self.pts[i].0, self.pts[j].0, u),
            lerp(self.pts[i].1, self.pts[j].1, u),
        );
        let t = (
            lerp(self.tangents[i].0, self.tangents[j].0, u),
            lerp(self.tangents[i].1, self.tangents[j].1, u),
        );
        let len = (t.0 * t.0 + t.1 * t.1).sqrt().max(1e-12);
        (p, (t.0 / len, t.1 / len))
    }

    fn length(&self) -> f64 {
        *self.s.last().unwrap_or(&0.0)
    }
}

/// Distance from a 2-D point to an oriented rectangle (centre, unit axis, half extents).
fn point_rect_distance(p: (f64, f64), c: (f64, f64), axis: (f64, f64), half: (f64, f64)) -> f64 {
    let (dx, dz) = (p.0 - c.0, p.1 - c.1);
    let u = (dx * axis.0 + dz * axis.1).abs() - half.0;
    let v = (dx * axis.1 - dz * axis.0).abs() - half.1;
    (u.max(0.0).powi(2) + v.max(0.0).powi(2)).sqrt()
}

/// One ray hit, enough to shade it.
#[derive(Clone, Copy, Debug)]
pub struct Hit {
    pub t: f64,
    pub point: Vec3,
    pub normal: Vec3,
    pub surface: Surface,
}

#[derive(Clone, Copy, Debug)]
pub enum Surface {
    Ground,
    Box { index: usize, axis: usize },
}

/// What a shaded sample looks like: lit colour in [0, 1], class, LiDAR reflectance.
#[derive(Clone, Copy, Debug)]
pub struct Shade {
    pub rgb: [f64; 3],
    pub class: Class,
    pub reflectance: f64,
}

pub struct Scene {
    /// Unit ground normal pointing down (along the cameras' y axes), and its offset:
    /// ground points satisfy `down . p = height`.
    down: Vec3,
    height: f64,
    ex: Vec3,
    ez: Vec3,
    path: PathMap,
    statics: Vec<Obb>,
    movers: Vec<Mover>,
    seed: u64,
    sun: Vec3,
    texture: Texture,
    /// Arc length of the first camera position on the path.
    pub s_first: f64,
}

impl Scene {
    /// Lays out a scene around the camera-0 poses of one drive, with surfaces of `texture`.
    pub fn build(seed: u64, cam_poses: &[Pose], texture: Texture) -> Scene {
        let mut rng = ChaCha8Rng::seed_from_u64(mix64(seed ^ 0x5343_454e_45));
        // Ground: 1.65 m below the mean camera position, normal = mean camera down axis.
        let mut down = Vec3::default();
        for p in cam_poses {
            down = down + p.r.col(1);
        }
        let down = down.normalized();
        let height = cam_poses.iter().map(|p| down.dot(p.t)).sum::<f64>() / cam_poses.len() as f64
            + CAMERA_HEIGHT;
        let x0 = cam_poses[0].r.col(0);
        let ex = (x0 - down * x0.dot(down)).normalized();
        let ez = ex.cross(down);
        let g = |p: Vec3| (p.dot(ex), p.dot(ez));
        let heading = |p: &Pose| {
            let f = g(p.r.col(2));
            let n = (f.0 * f.0 + f.1 * f.1).sqrt().max(1e-12);
            (f.0 / n, f.1 / n)
        };
        let (first, last) = (cam_poses[0], cam_poses[cam_poses.len() - 1]);
        let (h0, h1) = (heading(&first), heading(&last));
        let (p0, p1) = (g(first.t), g(last.t));
        let mut poly = vec![(p0.0 - h0.0 * PATH_BEFORE, p0.1 - h0.1 * PATH_BEFORE)];
        poly.extend(cam_poses.iter().map(|p| g(p.t)));
        poly.push((p1.0 + h1.0 * PATH_AFTER, p1.1 + h1.1 * PATH_AFTER));
        let path = PathMap::new(&poly);
        let s_first = PATH_BEFORE.min(path.length());

        let mut scene = Scene {
            down,
            height,
            ex,
            ez,
            path,
            statics: Vec::new(),
            movers: Vec::new(),
            seed,
            sun: Vec3(-0.35, -0.85, 0.4).normalized(),
            texture,
            s_first,
        };
        scene.place_buildings(&mut rng);
        scene.place_parked_cars(&mut rng);
        scene.place_movers(&mut rng, cam_poses.len());
        scene
    }

    fn ground_point(&self, a: f64, b: f64, up: f64) -> Vec3 {
        self.ex * a + self.ez * b + self.down * (self.height - up)
    }

    /// A box standing on the ground at 2-D centre `c`, long axis `t`, bottom at `bottom`.
    fn standing_box(
        &self,
        c: (f64, f64),
        t: (f64, f64),
        size: [f64; 3],
        bottom: f64,
        material: Material,
    ) -> Obb {
        let along = self.ex * t.0 + self.ez * t.1;
        let up = -self.down;
        let right = along.cross(up);
        let half = [size[0] / 2.0, size[1] / 2.0, size[2] / 2.0];
        Obb {
            centre: self.ground_point(c.0, c.1, bottom + half[1]),
            axes: [along, up, right],
            half,
            material,
            moving: false,
        }
    }

    /// True if the rectangle keeps `clearance` metres from every path sample near it.
    fn clear_of_path(
        &self,
        c: (f64, f64),
        t: (f64, f64),
        half: (f64, f64),
        clearance: f64,
    ) -> bool {
        let reach = half.0.max(half.1) + clearance + 2.0;
        self.path.pts.iter().all(|p| {
            let far = (p.0 - c.0).abs() > reach || (p.1 - c.1).abs() > reach;
            far || point_rect_distance(*p, c, t, half) >= clearance
        })
    }

    fn place_buildings(&mut self, rng: &mut ChaCha8Rng) {
        const PALETTE: [[f64; 3]; 6] = [
            [0.78, 0.70, 0.58],
            [0.62, 0.32, 0.24],
            [0.55, 0.55, 0.56],
            [0.85, 0.83, 0.78],
            [0.45, 0.52, 0.62],
            [0.70, 0.60, 0.40],
        ];
        let len = self.path.length();
        for (side, inner) in [(1.0, WALK_RIGHT), (-1.0, -WALK_LEFT)] {
            let mut s = rng.random_range(0.0..5.0);
            while s < len {
                let length: f64 = rng.random_range(8.0..22.0);
                let depth: f64 = rng.random_range(8.0..16.0);
                let height: f64 = rng.random_range(5.0..22.0);
                let setback = inner + rng.random_range(0.5..4.0);
                let vacant = rng.random_bool(0.12);
                let albedo = PALETTE[rng.random_range(0..PALETTE.len())];
                let tint: f64 = rng.random_range(0.85..1.1);
                let bseed = rng.random::<u64>();
                let (p, t) = self.path.at(s + length / 2.0);
                let right = (t.1, -t.0);
                let off = side * (setback + depth / 2.0);
                let c = (p.0 + right.0 * off, p.1 + right.1 * off);
                if !vacant && self.clear_of_path(c, t, (length / 2.0, depth / 2.0), inner - 0.3) {
                    let material = Material::Building {
                        albedo: albedo.map(|x| (x * tint).min(1.0)),
                        seed: bseed,
                    };
                    // Sunk 0.5 m into the ground so a tilted ground plane leaves no gap.
                    let b = self.standing_box(c, t, [length, height + 0.5, depth], -0.5, material);
                    self.statics.push(b);
                }
                s += length + rng.random_range(0.5..6.0);
            }
        }
    }

    fn car_boxes(
        &self,
        c: (f64, f64),
        t: (f64, f64),
        body: [f64; 3],
        seed: u64,
        moving: bool,
    ) -> [Obb; 2] {
        let b = self.standing_box(
            c,
            t,
            [4.2, 0.8, 1.8],
            0.25,
            Material::CarBody { albedo: body, seed },
        );
        // Cabin: shorter and narrower, set back 0.3 m from the centre.
        let cc = (c.0 - t.0 * 0.3, c.1 - t.1 * 0.3);
        let cabin = self.standing_box(
            cc,
            t,
            [2.3, 0.62, 1.6],
            1.05,
            Material::CarCabin { albedo: body, seed },
        );
        [Obb { moving, ..b }, Obb { moving, ..cabin }]
    }

    fn random_car_colour(rng: &mut ChaCha8Rng) -> [f64; 3] {
        const CARS: [[f64; 3]; 7] = [
            [0.75, 0.08, 0.07],
            [0.10, 0.22, 0.60],
            [0.85, 0.85, 0.82],
            [0.12, 0.12, 0.13],
            [0.50, 0.52, 0.55],
            [0.10, 0.45, 0.20],
            [0.85, 0.65, 0.10],
        ];
        CARS[rng.random_range(0..CARS.len())]
    }

    fn place_parked_cars(&mut self, rng: &mut ChaCha8Rng) {
        let len = self.path.length();
        for l in PARKING {
            let mut s = rng.random_range(2.0..8.0);
            while s < len {
                let parked = rng.random_bool(0.65);
                let body = Self::random_car_colour(rng);
                let seed = rng.random::<u64>();
                let jitter: f64 = rng.random_range(-0.15..0.15);
                let (p, t) = self.path.at(s);
                let right = (t.1, -t.0);
                let c = (p.0 + right.0 * (l + jitter), p.1 + right.1 * (l + jitter));
                if parked && self.clear_of_path(c, t, (2.1, 0.9), 1.5) {
                    let boxes = self.car_boxes(c, t, body, seed, false);
                    self.statics.extend(boxes);
                }
                s += rng.random_range(5.5..12.0);
            }
        }
    }

    fn place_movers(&mut self, rng: &mut ChaCha8Rng, frames: usize) {
        let n = rng.random_range(3..7);
        let drive_len = frames as f64 * 1.3;
        for _ in 0..n {
            let s0 = self.s_first + rng.random_range(-15.0..drive_len + 70.0);
            self.movers.push(Mover {
                s0,
                speed: rng.random_range(6.0..13.0),
                direction: if rng.random_bool(0.6) { -1.0 } else { 1.0 },
                body: Self::random_car_colour(rng),
                seed: rng.random::<u64>(),
            });
        }
    }

    /// Every box at time `time` (seconds since the drive's first frame): the static ones
    /// and the moving cars where they are then.
    pub fn boxes_at(&self, time: f64) -> Vec<Obb> {
        let mut out = self.statics.clone();
        for m in &self.movers {
            let (p, t) = self.path.at(m.s0 + m.direction * m.speed * time);
            let right = (t.1, -t.0);
            let c = (p.0 + right.0 * MOVING_LANE, p.1 + right.1 * MOVING_LANE);
            let heading = (t.0 * m.direction, t.1 * m.direction);
            out.extend(self.car_boxes(c, heading, m.body, m.seed, true));
        }
        out
    }

    /// Boxes that can be seen from `origin` looking along `forward` (`None`: all around),
    /// within `range` metres, sorted by a lower bound of their distance from `origin`
    /// (the third field), so that [`Scene::trace`] can stop at the first box farther than
    /// its nearest hit.
    pub fn cull<'a>(
        boxes: &'a [Obb],
        origin: Vec3,
        forward: Option<Vec3>,
        range: f64,
    ) -> Vec<(usize, &'a Obb, f64)> {
        let mut v: Vec<(usize, &'a Obb, f64)> = boxes
            .iter()
            .enumerate()
            .filter_map(|(i, b)| {
                let rel = b.centre - origin;
                let r = b.radius();
                let near = (rel.norm() - r).max(0.0);
                (near < range && forward.is_none_or(|f| rel.dot(f) > -r)).then_some((i, b, near))
            })
            .collect();
        v.sort_by(|a, b| a.2.total_cmp(&b.2).then(a.0.cmp(&b.0)));
        v
    }

    /// Nearest hit along `o + t d`, `t` in units of `|d|`; `None` is the sky.
    pub fn trace(&self, boxes: &[(usize, &Obb, f64)], o: Vec3, d: Vec3, t_max: f64) -> Option<Hit> {
        let mut best: Option<Hit> = None;
        let mut t_best = t_max;
        let dn = self.down.dot(d);
        if dn > 1e-12 {
            let t = (self.height - self.down.dot(o)) / dn;
            if t > 1e-6 && t < t_best {
                t_best = t;
                best = Some(Hit {
                    t,
                    point: o + d * t,
                    normal: -self.down,
                    surface: Surface::Ground,
                });
            }
        }
        let inv_len = 1.0 / d.norm();
        for &(index, b, near) in boxes {
            if near * inv_len > t_best {
                break; // every remaining box is farther than the current hit
            }
            if let Some((t, axis, normal)) = b.intersect(o, d, t_best) {
                if t < t_best {
                    t_best = t;
                    best = Some(Hit {
                        t,
                        point: o + d * t,
                        normal,
                        surface: Surface::Box { index, axis },
                    });
                }
            }
        }
        best
    }

    /// Sky colour for a ray direction: a gradient from the horizon to the zenith.
    pub fn sky(&self, d: Vec3) -> [f64; 3] {
        let e = (-self.down).dot(d.normalized()).max(0.0).sqrt();
        [
            lerp(0.78, 0.38, e),
            lerp(0.84, 0.56, e),
            lerp(0.92, 0.86, e),
        ]
    }

    /// Albedo, class and reflectance of a hit, lit by ambient plus a Lambertian sun.
    /// `footprint` is the size of a pixel on the surface (metres), for texture filtering.
    pub fn shade(&self, boxes: &[Obb], hit: &Hit, footprint: f64) -> Shade {
        let (mut albedo, class) = match hit.surface {
            Surface::Ground => self.ground_albedo(hit.point, footprint),
            Surface::Box { index, axis } => box_albedo(&boxes[index], axis, hit.point, footprint),
        };
        if self.texture == Texture::Rich {
            let (seed, u, v) = match hit.surface {
                Surface::Ground => (self.seed, hit.point.dot(self.ex), hit.point.dot(self.ez)),
                Surface::Box { index, axis } => {
                    let b = &boxes[index];
                    let (h, y) = face_coords(b, axis, hit.point);
                    (box_seed(b) ^ axis as u64, h, y)
                }
            };
            let m = rich_detail(seed, u, v, footprint);
            albedo = albedo.map(|a| (a * m).clamp(0.0, 1.0));
        }
        let light = 0.5 + 0.6 * hit.normal.dot(self.sun).max(0.0);
        let reflectance = 0.05 + 0.9 * (albedo[0] + albedo[1] + albedo[2]) / 3.0;
        Shade {
            rgb: albedo.map(|a| (a * light).min(1.0)),
            class,
            reflectance,
        }
    }

    fn ground_albedo(&self, p: Vec3, fp: f64) -> ([f64; 3], Class) {
        let (a, b) = (p.dot(self.ex), p.dot(self.ez));
        let seed = self.seed;
        let sl = self.path.query(a, b);
        let l = sl.map(|x| x.1);
        match l {
            Some(l) if (ROAD_LEFT..=ROAD_RIGHT).contains(&l) => {
                let s = sl.map(|x| x.0).unwrap_or(0.0);
                let n = fbm(seed ^ 0xa5, a, b, 3.0, 10, 0.8, fp);
                let patch = fbm(seed ^ 0xa6, a, b, 12.0, 2, 0.5, fp);
                let g = (0.32 + 0.55 * n + 0.05 * patch).clamp(0.03, 0.9);
                let asphalt = [g, g, g * 1.04];
                // Marking coverage, anti-aliased over one footprint.
                let line = |centre: f64, half: f64| {
                    smoothstep(-fp / 2.0, fp / 2.0, half - (l - centre).abs())
                };
                let dash_phase = s.rem_euclid(6.0);
                let dash = smoothstep(-fp / 2.0, fp / 2.0, 1.5 - (dash_phase - 1.5).abs());
                let cover = (line(LANE_DIVIDER, 0.075) * dash)
                    .max(line(EDGE_LINES[0], 0.08))
                    .max(line(EDGE_LINES[1], 0.08));
                let paint = 0.80 + 0.08 * n;
                let rgb = [
                    lerp(asphalt[0], paint, cover),
                    lerp(asphalt[1], paint, cover),
                    lerp(asphalt[2], paint * 0.97, cover),
                ];
                (
                    rgb,
                    if cover > 0.5 {
                        Class::LaneMarking
                    } else {
                        Class::Road
                    },
                )
            }
            Some(l) if (WALK_LEFT..=WALK_RIGHT).contains(&l) => {
                let s = sl.map(|x| x.0).unwrap_or(0.0);
                // Paving slabs of 0.6 m with darker joints.
                let joint = |x: f64| {
                    let d = (x.rem_euclid(0.6) - 0.3).abs();
                    smoothstep(-fp / 2.0, fp / 2.0, d - 0.27)
                };
                let j = joint(s).max(joint(l));
                let n = fbm(seed ^ 0xb1, a, b, 2.0, 9, 0.8, fp);
                let g = (0.56 + 0.5 * n - 0.18 * j).clamp(0.03, 0.97);
                ([g * 1.02, g, g * 0.96], Class::Sidewalk)
            }
            _ => {
                let n = fbm(seed ^ 0xc3, a, b, 4.0, 10, 0.8, fp);
                let m = fbm(seed ^ 0xc4, a, b, 15.0, 2, 0.5, fp);
                let k = (1.0 + 1.0 * n).clamp(0.1, 2.5);
                ([(0.30 + 0.1 * m) * k, 0.36 * k, 0.16 * k], Class::Terrain)
            }
        }
    }
}

/// Coordinates on a box face: (horizontal along the face from its corner, height from the
/// bottom), for the face whose normal is `axis`.
fn face_coords(b: &Obb, axis: usize, p: Vec3) -> (f64, f64) {
    let rel = p - b.centre;
    let x = rel.dot(b.axes[0]) + b.half[0];
    let y = rel.dot(b.axes[1]) + b.half[1];
    let z = rel.dot(b.axes[2]) + b.half[2];
    match axis {
        0 => (z, y),
        1 => (x, z),
        _ => (x, y),
    }
}

fn box_albedo(b: &Obb, axis: usize, p: Vec3, fp: f64) -> ([f64; 3], Class) {
    let (h, y) = face_coords(b, axis, p);
    let cover = |x: f64, period: f64, lo: f64, hi: f64| {
        let f = x.rem_euclid(period);
        smoothstep(-fp / 2.0, fp / 2.0, f - lo) * smoothstep(-fp / 2.0, fp / 2.0, hi - f)
    };
    match b.material {
        Material::Building { albedo, seed } => {
            let n = fbm(seed, h, y + 7.0 * axis as f64, 2.5, 10, 0.8, fp);
            let wall = albedo.map(|a| (a * (1.0 + 1.0 * n)).clamp(0.03, 0.97));
            if axis == 1 {
                let g = 0.35 + 0.15 * n;
                return ([g, g, g], Class::Building);
            }
            // Windows: 2.8 m bays, 3.2 m storeys, none on the ground floor; glass varies
            // per window so facades do not repeat exactly.
            let floor_y = y - 0.5; // box sunk 0.5 m into the ground
            let win = if floor_y > 3.2 {
                cover(h, 2.8, 0.7, 2.1) * cover(floor_y, 3.2, 0.9, 2.5)
            } else {
                0.0
            };
            let wid = crate::noise::hash2(
                seed,
                (h / 2.8).floor() as i64,
                (floor_y / 3.2).floor() as i64,
            );
            let gn = fbm(seed ^ 0x77, h, y, 1.0, 6, 0.7, fp);
            let glass = [
                0.10 + 0.12 * wid + 0.05 * gn,
                0.13 + 0.12 * wid + 0.05 * gn,
                0.18 + 0.14 * wid + 0.05 * gn,
            ];
            let rgb = [
                lerp(wall[0], glass[0], win),
                lerp(wall[1], glass[1], win),
                lerp(wall[2], glass[2], win),
            ];
            (rgb.map(|x| x.clamp(0.0, 1.0)), Class::Building)
        }
        Material::CarBody { albedo, seed } => {
            let n = fbm(seed, h, y + 3.0 * axis as f64, 1.2, 8, 0.8, fp);
            // Dark band along the bottom (bumpers, wheels).
            let band = smoothstep(-fp / 2.0, fp / 2.0, 0.22 - y);
            let body = albedo.map(|a| a * (1.0 + 0.7 * n));
            let dark = 0.08 + 0.04 * n;
            (
                body.map(|x| lerp(x, dark, band).clamp(0.0, 1.0)),
                Class::Car,
            )
        }
        Material::CarCabin { albedo, seed } => {
            let n = fbm(seed ^ 0x99, h, y + 3.0 * axis as f64, 1.0, 7, 0.7, fp);
            let width = if axis == 0 { 1.6 } else { 2.3 };
            let win = if axis == 1 {
                0.0
            } else {
                cover(h, 100.0, 0.12, width - 0.12) * cover(y, 100.0, 0.08, 0.55)
            };
            let body = albedo.map(|a| a * (1.0 + 0.3 * n));
            let glass = [0.08 + 0.04 * n, 0.10 + 0.04 * n, 0.13 + 0.05 * n];
            let rgb = [
                lerp(body[0], glass[0], win),
                lerp(body[1], glass[1], win),
                lerp(body[2], glass[2], win),
            ];
            (rgb.map(|x| x.clamp(0.0, 1.0)), Class::Car)
        }
    }
}

/// The seed of a box's material (its texture stays with it, moving or not).
fn box_seed(b: &Obb) -> u64 {
    match b.material {
        Material::Building { seed, .. }
        | Material::CarBody { seed, .. }
        | Material::CarCabin { seed, .. } => mix64(seed ^ 0x7269_6368),
    }
}

/// The rich texture's albedo factor at surface coordinates `(u, v)` (metres): scale-free
/// noise (octaves from 4 m down to 4 mm, amplitude 0.9 per octave) kept down to 1.5-3 pixel
/// footprints, so that every surface shows contrast at the pixel scale at any distance,
/// what per-pixel photometric matching needs; factor mostly within 0.45-1.55.
fn rich_detail(seed: u64, u: f64, v: f64, footprint: f64) -> f64 {
    let n = fbm_faded(
        mix64(seed ^ 0x6465_7461_696c),
        u,
        v,
        4.0,
        10,
        0.9,
        footprint,
        (1.5, 3.0),
    );
    (1.0 + 0.55 * n).clamp(0.25, 1.9)
}
