//! The synthetic campus: two streets meeting at a corner, lined with
//! buildings whose facades carry windows, with road markings, sidewalks,
//! lawns, trees, lamp poles and parked cars. World frame: metres, x east,
//! y north, z up; the ground is z = 0.
//!
//! The other scene, [`SceneKind::Tunnel`], is the degenerate case for
//! LiDAR odometry: a straight bored tube along +x with smooth walls and a
//! flat road, longer than the sensor's range ahead of and behind the drive,
//! so nothing the sensor sees constrains translation along the axis.
//!
//! Everything visible is an analytic primitive (the ground plane, axis-
//! aligned boxes, vertical cylinders, spheres, the tunnel's bore) in a small
//! BVH. Surface
//! colour is a function of the surface point alone (albedo under a fixed
//! sun, no shadows), so the colour a camera sees and the ground-truth colour
//! of a LiDAR point on the same surface are the same number.

use glam::DVec3;

use super::rng::{fbm, hash3, unit, value_noise, Stream};
use crate::geometry::pose::Se3;

/// Which world `synth` lays out, and the drive through it.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Default,
    serde::Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum SceneKind {
    /// Two streets, a stop and a left turn (the default).
    #[default]
    Campus,
    /// A straight featureless tube: translation along it is unobservable.
    Tunnel,
}

impl SceneKind {
    /// The most frames (10 Hz) the drive stays inside the scene for.
    pub fn max_frames(self) -> u32 {
        match self {
            // The campus ends after about 30 s of driving.
            SceneKind::Campus => 300,
            // 60 s (347 m) and the 100 m range still end inside the tube.
            SceneKind::Tunnel => 600,
        }
    }
}

/// The tunnel's bore: radius, height of its axis above the road, and the
/// extent along x (the drive starts at x = 0 and heads along +x).
pub const TUNNEL_RADIUS: f64 = 5.5;
pub const TUNNEL_AXIS_Z: f64 = 2.5;
pub const TUNNEL_X: (f64, f64) = (-150.0, 650.0);

/// Street A runs along +x at y in [-ROAD_HALF, ROAD_HALF]; street B runs
/// along +y at x in [B_X - ROAD_HALF, B_X + ROAD_HALF]; they meet at the corner.
pub const ROAD_HALF: f64 = 6.0;
pub const SIDEWALK: f64 = 3.0;
pub const B_X: f64 = 48.0;
pub const A_X_MIN: f64 = -40.0;
pub const B_Y_MAX: f64 = 220.0;

#[derive(Debug, Clone, Copy)]
pub enum Shape {
    Box {
        min: DVec3,
        max: DVec3,
    },
    /// Vertical cylinder standing on `base` (its bottom centre).
    Cylinder {
        base: DVec3,
        radius: f64,
        height: f64,
    },
    Sphere {
        centre: DVec3,
        radius: f64,
    },
    /// A horizontal bore along x, seen from inside: the cylinder surface of
    /// `radius` about the line (y, z) = `axis`, for x in `x_range`. Its solid
    /// is the rock around the bore.
    Tube {
        axis: (f64, f64),
        radius: f64,
        x_range: (f64, f64),
    },
}

#[derive(Debug, Clone, Copy)]
pub enum Material {
    Facade(FacadeStyle),
    Roof,
    CarBody([f64; 3]),
    CarGlass,
    Pole,
    LampHead,
    Trunk,
    Foliage(u64),
    /// The tunnel's smooth concrete lining.
    Lining,
}

#[derive(Debug, Clone, Copy)]
pub struct FacadeStyle {
    pub colour: [f64; 3],
    pub seed: u64,
    pub window_w: f64,
    pub window_h: f64,
    pub bay: f64,
    pub floor: f64,
}

#[derive(Debug, Clone, Copy)]
pub struct Prim {
    pub shape: Shape,
    pub material: Material,
}

/// What a ray hit.
#[derive(Debug, Clone, Copy)]
pub struct Hit {
    pub t: f64,
    pub point: DVec3,
    pub normal: DVec3,
    /// Index into `Scene::prims`, or `GROUND`.
    pub prim: u32,
}

pub const GROUND: u32 = u32::MAX;

#[derive(Debug, Clone, Copy)]
struct Aabb {
    min: DVec3,
    max: DVec3,
}

impl Aabb {
    fn of(shape: &Shape) -> Aabb {
        match *shape {
            Shape::Box { min, max } => Aabb { min, max },
            Shape::Cylinder {
                base,
                radius,
                height,
            } => Aabb {
                min: base - DVec3::new(radius, radius, 0.0),
                max: base + DVec3::new(radius, radius, height),
            },
            Shape::Sphere { centre, radius } => Aabb {
                min: centre - DVec3::splat(radius),
                max: centre + DVec3::splat(radius),
            },
            Shape::Tube {
                axis: (y, z),
                radius,
                x_range: (x0, x1),
            } => Aabb {
                min: DVec3::new(x0, y - radius, z - radius),
                max: DVec3::new(x1, y + radius, z + radius),
            },
        }
    }

    fn union(a: Aabb, b: Aabb) -> Aabb {
        Aabb {
            min: a.min.min(b.min),
            max: a.max.max(b.max),
        }
    }

    /// Entry distance of the ray into the box, if it enters before `t_max`.
    fn enter(&self, origin: DVec3, inv_dir: DVec3, t_max: f64) -> Option<f64> {
        let t0 = (self.min - origin) * inv_dir;
        let t1 = (self.max - origin) * inv_dir;
        let near = t0.min(t1).max_element().max(0.0);
        let far = t0.max(t1).min_element().min(t_max);
        (near <= far).then_some(near)
    }
}

enum Node {
    Leaf {
        bounds: Aabb,
        first: usize,
        count: usize,
    },
    Inner {
        bounds: Aabb,
        left: usize,
        right: usize,
    },
}

pub struct Scene {
    pub prims: Vec<Prim>,
    nodes: Vec<Node>,
    order: Vec<usize>,
    pub seed: u64,
    pub kind: SceneKind,
}

/// Sun direction (towards the sun) for the fixed Lambertian shading.
fn sun() -> DVec3 {
    DVec3::new(0.45, -0.35, 0.82).normalize()
}

impl Scene {
    /// Lay out the scene of `kind` from `seed`.
    pub fn new(kind: SceneKind, seed: u64) -> Scene {
        match kind {
            SceneKind::Campus => Scene::campus(seed),
            SceneKind::Tunnel => Scene::tunnel(seed),
        }
    }

    /// `T_world_lidar` of the drive through this scene at `t_ns` (ns from
    /// the log start).
    pub fn rig_pose(&self, t_ns: i64) -> Se3 {
        match self.kind {
            SceneKind::Campus => super::trajectory::rig_pose(t_ns),
            SceneKind::Tunnel => super::trajectory::tunnel_pose(t_ns),
        }
    }

    /// The tunnel: one smooth bore over a flat road, nothing else. The seed
    /// only varies the lining's and the road's colour texture.
    pub fn tunnel(seed: u64) -> Scene {
        let mut scene = Scene {
            prims: vec![Prim {
                shape: Shape::Tube {
                    axis: (0.0, TUNNEL_AXIS_Z),
                    radius: TUNNEL_RADIUS,
                    x_range: TUNNEL_X,
                },
                material: Material::Lining,
            }],
            nodes: Vec::new(),
            order: Vec::new(),
            seed,
            kind: SceneKind::Tunnel,
        };
        scene.build_bvh();
        scene
    }

    /// Lay out the campus from `seed`.
    pub fn campus(seed: u64) -> Scene {
        let mut prims = Vec::new();
        let mut rng = Stream::new(seed, 1);
        let setback = ROAD_HALF + SIDEWALK + 1.0;
        // Street A, north side (stops short of the corner plaza), and south side.
        buildings_along(
            &mut prims,
            &mut rng,
            A_X_MIN,
            B_X - 22.0,
            Side::North(setback),
        );
        buildings_along(
            &mut prims,
            &mut rng,
            A_X_MIN,
            B_X + 30.0,
            Side::South(-setback),
        );
        // Street B, west side (north of the plaza) and east side.
        buildings_along(
            &mut prims,
            &mut rng,
            26.0,
            B_Y_MAX,
            Side::West(B_X - setback),
        );
        buildings_along(
            &mut prims,
            &mut rng,
            setback,
            B_Y_MAX,
            Side::East(B_X + setback),
        );

        // Trees and lamp poles on the sidewalks, trees on the corner plaza.
        let walk = ROAD_HALF + 1.2;
        let mut x = A_X_MIN + 3.0;
        while x < B_X + 25.0 {
            let near_corner = (x - B_X).abs() < ROAD_HALF + 2.0;
            if !near_corner && rng.chance(0.8) {
                let jitter = rng.uniform(-1.0, 1.0);
                tree(&mut prims, &mut rng, DVec3::new(x + jitter, -walk, 0.0));
            }
            if x < B_X - ROAD_HALF - 4.0 && rng.chance(0.5) {
                let jitter = rng.uniform(-1.0, 1.0);
                tree(&mut prims, &mut rng, DVec3::new(x + jitter, walk, 0.0));
            }
            if (x / 8.0).round() as i64 % 2 == 0 && !near_corner {
                pole(&mut prims, DVec3::new(x + 3.0, walk + 0.6, 0.0));
            }
            x += 8.0 + rng.uniform(-1.5, 1.5);
        }
        let mut y = ROAD_HALF + 4.0;
        while y < B_Y_MAX - 10.0 {
            if rng.chance(0.75) {
                let jitter = rng.uniform(-1.0, 1.0);
                tree(
                    &mut prims,
                    &mut rng,
                    DVec3::new(B_X + walk, y + jitter, 0.0),
                );
            }
            if y > 26.0 && rng.chance(0.5) {
                tree(&mut prims, &mut rng, DVec3::new(B_X - walk, y, 0.0));
            }
            if (y / 8.0).round() as i64 % 2 == 1 {
                pole(&mut prims, DVec3::new(B_X - walk - 0.6, y + 3.0, 0.0));
            }
            y += 8.0 + rng.uniform(-1.5, 1.5);
        }
        for _ in 0..7 {
            let p = DVec3::new(
                rng.uniform(30.0, B_X - walk - 3.0),
                rng.uniform(walk + 3.0, 24.0),
                0.0,
            );
            tree(&mut prims, &mut rng, p);
        }

        // Parked cars along the curbs, none near the corner the rig turns through.
        let mut x = A_X_MIN + 5.0;
        while x < B_X + 25.0 {
            if (x - B_X).abs() > ROAD_HALF + 8.0 && rng.chance(0.55) {
                let side = if rng.chance(0.5) { 1.0 } else { -1.0 };
                car(
                    &mut prims,
                    &mut rng,
                    DVec3::new(x, side * (ROAD_HALF - 1.2), 0.0),
                    true,
                );
            }
            x += 6.5 + rng.uniform(0.0, 3.0);
        }
        let mut y = ROAD_HALF + 12.0;
        while y < B_Y_MAX - 10.0 {
            if rng.chance(0.55) {
                let side = if rng.chance(0.5) { 1.0 } else { -1.0 };
                car(
                    &mut prims,
                    &mut rng,
                    DVec3::new(B_X + side * (ROAD_HALF - 1.2), y, 0.0),
                    false,
                );
            }
            y += 6.5 + rng.uniform(0.0, 3.0);
        }

        let mut scene = Scene {
            prims,
            nodes: Vec::new(),
            order: Vec::new(),
            seed,
            kind: SceneKind::Campus,
        };
        scene.build_bvh();
        scene
    }

    fn build_bvh(&mut self) {
        let bounds: Vec<Aabb> = self.prims.iter().map(|p| Aabb::of(&p.shape)).collect();
        self.order = (0..self.prims.len()).collect();
        self.nodes.clear();
        let n = self.order.len();
        if n > 0 {
            self.build_node(&bounds, 0, n);
        }
    }

    fn build_node(&mut self, bounds: &[Aabb], first: usize, count: usize) -> usize {
        let b = self.order[first..first + count]
            .iter()
            .map(|&i| bounds[i])
            .reduce(Aabb::union)
            .expect("non-empty node");
        let index = self.nodes.len();
        if count <= 4 {
            self.nodes.push(Node::Leaf {
                bounds: b,
                first,
                count,
            });
            return index;
        }
        let extent = b.max - b.min;
        let axis = if extent.x >= extent.y && extent.x >= extent.z {
            0
        } else if extent.y >= extent.z {
            1
        } else {
            2
        };
        let centre = |i: usize| (bounds[i].min[axis] + bounds[i].max[axis]) * 0.5;
        self.order[first..first + count]
            .sort_by(|&p, &q| centre(p).total_cmp(&centre(q)).then(p.cmp(&q)));
        self.nodes.push(Node::Leaf {
            bounds: b,
            first: 0,
            count: 0,
        }); // placeholder
        let half = count / 2;
        let left = self.build_node(bounds, first, half);
        let right = self.build_node(bounds, first + half, count - half);
        self.nodes[index] = Node::Inner {
            bounds: b,
            left,
            right,
        };
        index
    }

    /// Nearest hit along `origin + t * dir` with 1e-6 < t < t_max (dir need not be unit).
    pub fn intersect(&self, origin: DVec3, dir: DVec3, t_max: f64) -> Option<Hit> {
        let mut best: Option<Hit> = None;
        let mut limit = t_max;
        // Ground plane.
        if dir.z < 0.0 && origin.z > 0.0 {
            let t = -origin.z / dir.z;
            if t < limit {
                limit = t;
                best = Some(Hit {
                    t,
                    point: origin + dir * t,
                    normal: DVec3::Z,
                    prim: GROUND,
                });
            }
        }
        if self.nodes.is_empty() {
            return best;
        }
        let inv = DVec3::ONE / dir;
        let mut stack = [0usize; 64];
        let mut top = 1;
        while top > 0 {
            top -= 1;
            let node = &self.nodes[stack[top]];
            match node {
                Node::Leaf {
                    bounds,
                    first,
                    count,
                } => {
                    if bounds.enter(origin, inv, limit).is_none() {
                        continue;
                    }
                    for &i in &self.order[*first..first + count] {
                        if let Some((t, normal)) =
                            intersect_shape(&self.prims[i].shape, origin, dir, limit)
                        {
                            limit = t;
                            best = Some(Hit {
                                t,
                                point: origin + dir * t,
                                normal,
                                prim: i as u32,
                            });
                        }
                    }
                }
                Node::Inner {
                    bounds,
                    left,
                    right,
                } => {
                    if bounds.enter(origin, inv, limit).is_none() {
                        continue;
                    }
                    stack[top] = *right;
                    stack[top + 1] = *left;
                    top += 2;
                }
            }
        }
        best
    }

    /// The colour of the surface at a hit (8-bit scale, 0..255).
    pub fn shade(&self, hit: &Hit) -> [f64; 3] {
        let albedo = self.albedo(hit);
        let light = 0.55 + 0.45 * hit.normal.dot(sun()).max(0.0);
        albedo.map(|c| (c * light).clamp(0.0, 255.0))
    }

    /// LiDAR reflectivity in [0, 1] of the surface at a hit.
    pub fn reflectivity(&self, hit: &Hit) -> f64 {
        if hit.prim == GROUND {
            return match self.ground_kind(hit.point.x, hit.point.y) {
                Ground::Marking => 0.85,
                Ground::Road => 0.12,
                Ground::Sidewalk => 0.3,
                Ground::Lawn => 0.45,
            };
        }
        match self.prims[hit.prim as usize].material {
            Material::Facade(_) => 0.35,
            Material::Roof => 0.2,
            Material::CarBody(_) => 0.5,
            Material::CarGlass => 0.05,
            Material::Pole => 0.6,
            Material::LampHead => 0.7,
            Material::Trunk => 0.3,
            Material::Foliage(_) => 0.4,
            Material::Lining => 0.35,
        }
    }

    fn ground_kind(&self, x: f64, y: f64) -> Ground {
        match self.kind {
            SceneKind::Campus => ground_kind(x, y),
            // A dashed centre line on the tunnel's road.
            SceneKind::Tunnel if y.abs() < 0.08 && x.rem_euclid(6.0) < 3.0 => Ground::Marking,
            SceneKind::Tunnel => Ground::Road,
        }
    }

    fn albedo(&self, hit: &Hit) -> [f64; 3] {
        let p = hit.point;
        if hit.prim == GROUND {
            return ground_albedo(self.seed, self.ground_kind(p.x, p.y), p.x, p.y);
        }
        match self.prims[hit.prim as usize].material {
            Material::Facade(style) => facade_albedo(&style, p, hit.normal),
            Material::Roof => grey(95.0 + 20.0 * fbm(self.seed ^ 9, p.x * 0.5, p.y * 0.5)),
            Material::CarBody(c) => c,
            Material::CarGlass => [30.0, 38.0, 48.0],
            Material::Pole => grey(120.0),
            Material::LampHead => [235.0, 225.0, 190.0],
            Material::Trunk => {
                let n = value_noise(self.seed ^ 3, p.z * 6.0, (p.x + p.y) * 6.0);
                [90.0 + 30.0 * n, 65.0 + 20.0 * n, 45.0]
            }
            Material::Foliage(s) => {
                let n = fbm(s, p.x * 2.3 + p.z * 1.7, p.y * 2.3 - p.z * 1.1);
                let m = value_noise(s ^ 5, p.x * 7.0 + p.z * 5.0, p.y * 7.0);
                [40.0 + 50.0 * n, 85.0 + 70.0 * n + 25.0 * m, 35.0 + 25.0 * m]
            }
            Material::Lining => {
                // Smooth concrete: colour texture only, no geometry.
                let n = fbm(self.seed ^ 21, p.x * 0.4, (p.y + p.z) * 0.4);
                grey(125.0 + 35.0 * n)
            }
        }
    }

    /// Sky colour along a (world) direction.
    pub fn sky(&self, dir: DVec3) -> [f64; 3] {
        let d = dir.normalize();
        let up = d.z.max(0.0);
        let glow = d.dot(sun()).max(0.0).powi(24);
        let cloud = fbm(
            self.seed ^ 0xC10D,
            d.x / (d.z + 0.25) * 3.0,
            d.y / (d.z + 0.25) * 3.0,
        );
        let cloud = ((cloud - 0.55) * 3.0).clamp(0.0, 1.0) * (1.0 - up * 0.5);
        let base = [150.0 - 80.0 * up, 190.0 - 60.0 * up, 240.0 - 20.0 * up];
        std::array::from_fn(|k| (base[k] * (1.0 - cloud) + 245.0 * cloud + 60.0 * glow).min(255.0))
    }

    /// Ground-truth surface samples near the path: (point, true colour).
    /// Area-weighted on every primitive within `radius` of `centre` in x/y,
    /// plus the ground; deterministic from the scene seed.
    pub fn surface_samples(
        &self,
        centre: DVec3,
        radius: f64,
        per_m2: f64,
    ) -> Vec<(DVec3, [u8; 3])> {
        let mut out = Vec::new();
        let mut rng = Stream::new(self.seed, 99);
        let near = |p: DVec3| (p.truncate() - centre.truncate()).length() < radius;
        // Ground: a jittered grid.
        let step = 1.0 / per_m2.sqrt();
        let mut gx = centre.x - radius;
        while gx < centre.x + radius {
            let mut gy = centre.y - radius;
            while gy < centre.y + radius {
                let p = DVec3::new(
                    gx + rng.uniform(0.0, step),
                    gy + rng.uniform(0.0, step),
                    0.0,
                );
                if near(p) && self.is_exposed(p, DVec3::Z) {
                    let hit = Hit {
                        t: 0.0,
                        point: p,
                        normal: DVec3::Z,
                        prim: GROUND,
                    };
                    out.push((p, to_u8(self.shade(&hit))));
                }
                gy += step;
            }
            gx += step;
        }
        for (i, prim) in self.prims.iter().enumerate() {
            for (p, n) in sample_shape(&prim.shape, &mut rng, per_m2) {
                if near(p) && self.is_exposed(p, n) {
                    let hit = Hit {
                        t: 0.0,
                        point: p,
                        normal: n,
                        prim: i as u32,
                    };
                    out.push((p, to_u8(self.shade(&hit))));
                }
            }
        }
        out
    }

    /// A sample is kept when it is not buried inside another primitive
    /// (e.g. a box face against the ground, a trunk inside a crown).
    fn is_exposed(&self, p: DVec3, n: DVec3) -> bool {
        let probe = p + n * 0.02;
        !self.prims.iter().any(|q| contains(&q.shape, probe))
    }
}

pub fn to_u8(c: [f64; 3]) -> [u8; 3] {
    c.map(|x| (x + 0.5).floor().clamp(0.0, 255.0) as u8)
}

fn grey(v: f64) -> [f64; 3] {
    [v, v, v]
}

fn contains(shape: &Shape, p: DVec3) -> bool {
    match *shape {
        Shape::Box { min, max } => p.cmpgt(min).all() && p.cmplt(max).all(),
        Shape::Cylinder {
            base,
            radius,
            height,
        } => {
            (p.truncate() - base.truncate()).length() < radius
                && p.z > base.z
                && p.z < base.z + height
        }
        Shape::Sphere { centre, radius } => (p - centre).length() < radius,
        Shape::Tube {
            axis: (y, z),
            radius,
            x_range: (x0, x1),
        } => {
            let (dy, dz) = (p.y - y, p.z - z);
            p.x > x0 && p.x < x1 && dy * dy + dz * dz > radius * radius
        }
    }
}

fn intersect_shape(shape: &Shape, o: DVec3, d: DVec3, t_max: f64) -> Option<(f64, DVec3)> {
    const EPS: f64 = 1e-6;
    match *shape {
        Shape::Box { min, max } => {
            let inv = DVec3::ONE / d;
            let t0 = (min - o) * inv;
            let t1 = (max - o) * inv;
            let tn = t0.min(t1);
            let tf = t0.max(t1);
            let near = tn.max_element();
            let far = tf.min_element();
            if near > far || far < EPS || near > t_max {
                return None;
            }
            if near < EPS {
                return None; // origin inside: ignore (rays start outside solids)
            }
            let axis = if tn.x >= tn.y && tn.x >= tn.z {
                0
            } else if tn.y >= tn.z {
                1
            } else {
                2
            };
            let mut n = DVec3::ZERO;
            n[axis] = -d[axis].signum();
            Some((near, n))
        }
        Shape::Cylinder {
            base,
            radius,
            height,
        } => {
            let mut best: Option<(f64, DVec3)> = None;
            let (ox, oy) = (o.x - base.x, o.y - base.y);
            let a = d.x * d.x + d.y * d.y;
            if a > 1e-18 {
                let b = ox * d.x + oy * d.y;
                let c = ox * ox + oy * oy - radius * radius;
                let disc = b * b - a * c;
                if disc >= 0.0 {
                    let t = (-b - disc.sqrt()) / a;
                    if t > EPS && t < t_max {
                        let z = o.z + d.z * t;
                        if z >= base.z && z <= base.z + height {
                            let n = DVec3::new(ox + d.x * t, oy + d.y * t, 0.0) / radius;
                            best = Some((t, n));
                        }
                    }
                }
            }
            if d.z < 0.0 {
                let t = (base.z + height - o.z) / d.z;
                if t > EPS && t < best.map_or(t_max, |b| b.0) {
                    let (x, y) = (ox + d.x * t, oy + d.y * t);
                    if x * x + y * y <= radius * radius {
                        best = Some((t, DVec3::Z));
                    }
                }
            }
            best
        }
        Shape::Sphere { centre, radius } => {
            let oc = o - centre;
            let a = d.length_squared();
            let b = oc.dot(d);
            let c = oc.length_squared() - radius * radius;
            let disc = b * b - a * c;
            if disc < 0.0 {
                return None;
            }
            let t = (-b - disc.sqrt()) / a;
            (t > EPS && t < t_max).then(|| (t, (oc + d * t) / radius))
        }
        Shape::Tube {
            axis: (y, z),
            radius,
            x_range: (x0, x1),
        } => {
            let (oy, oz) = (o.y - y, o.z - z);
            let a = d.y * d.y + d.z * d.z;
            if a <= 1e-18 {
                return None; // parallel to the axis: never reaches the wall
            }
            let b = oy * d.y + oz * d.z;
            let c = oy * oy + oz * oz - radius * radius;
            let disc = b * b - a * c;
            if disc < 0.0 {
                return None;
            }
            let root = disc.sqrt();
            for t in [(-b - root) / a, (-b + root) / a] {
                let x = o.x + d.x * t;
                if t > EPS && t < t_max && x >= x0 && x <= x1 {
                    let n = DVec3::new(0.0, oy + d.y * t, oz + d.z * t) / radius;
                    // Facing the ray: inwards from inside the bore.
                    return Some((t, if n.dot(d) > 0.0 { -n } else { n }));
                }
            }
            None
        }
    }
}

/// Points (with normals) on a shape's surface, about `per_m2` per square metre.
fn sample_shape(shape: &Shape, rng: &mut Stream, per_m2: f64) -> Vec<(DVec3, DVec3)> {
    let mut out = Vec::new();
    let count = |area: f64, rng: &mut Stream| {
        let x = area * per_m2;
        x.floor() as usize + rng.chance(x.fract()) as usize
    };
    match *shape {
        Shape::Box { min, max } => {
            let e = max - min;
            for axis in 0..3 {
                let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
                for side in [0.0, 1.0] {
                    let n_samples = count(e[u] * e[v], rng);
                    for _ in 0..n_samples {
                        let mut p = min;
                        p[axis] += side * e[axis];
                        p[u] += rng.uniform(0.0, e[u]);
                        p[v] += rng.uniform(0.0, e[v]);
                        let mut n = DVec3::ZERO;
                        n[axis] = if side > 0.0 { 1.0 } else { -1.0 };
                        out.push((p, n));
                    }
                }
            }
        }
        Shape::Cylinder {
            base,
            radius,
            height,
        } => {
            for _ in 0..count(std::f64::consts::TAU * radius * height, rng) {
                let a = rng.uniform(0.0, std::f64::consts::TAU);
                let n = DVec3::new(a.cos(), a.sin(), 0.0);
                out.push((base + n * radius + DVec3::Z * rng.uniform(0.0, height), n));
            }
        }
        Shape::Tube {
            axis: (y, z),
            radius,
            x_range: (x0, x1),
        } => {
            // The inner surface above the road (below it is buried).
            for _ in 0..count(std::f64::consts::TAU * radius * (x1 - x0), rng) {
                let a = rng.uniform(0.0, std::f64::consts::TAU);
                let x = rng.uniform(x0, x1);
                let outward = DVec3::new(0.0, a.cos(), a.sin());
                let p = DVec3::new(x, y, z) + outward * radius;
                if p.z > 0.0 {
                    out.push((p, -outward));
                }
            }
        }
        Shape::Sphere { centre, radius } => {
            for _ in 0..count(4.0 * std::f64::consts::PI * radius * radius, rng) {
                let z = rng.uniform(-1.0, 1.0);
                let a = rng.uniform(0.0, std::f64::consts::TAU);
                let r = (1.0 - z * z).sqrt();
                let n = DVec3::new(r * a.cos(), r * a.sin(), z);
                out.push((centre + n * radius, n));
            }
        }
    }
    out
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Ground {
    Road,
    Marking,
    Sidewalk,
    Lawn,
}

fn ground_kind(x: f64, y: f64) -> Ground {
    let on_a = (A_X_MIN..B_X + ROAD_HALF).contains(&x) && y.abs() < ROAD_HALF;
    let on_b = (x - B_X).abs() < ROAD_HALF && (-ROAD_HALF..B_Y_MAX).contains(&y);
    let in_corner = on_a && on_b;
    if on_a || on_b {
        // Dashed centre lines and solid edge lines; a zebra crossing before the corner.
        if on_a && !in_corner {
            if y.abs() < 0.08 && x.rem_euclid(6.0) < 3.0 {
                return Ground::Marking;
            }
            if (y.abs() - (ROAD_HALF - 0.35)).abs() < 0.08 {
                return Ground::Marking;
            }
            let zebra = (B_X - ROAD_HALF - 4.0..B_X - ROAD_HALF - 1.0).contains(&x);
            if zebra && y.rem_euclid(1.2) < 0.6 {
                return Ground::Marking;
            }
        }
        if on_b && !in_corner {
            let dx = x - B_X;
            if dx.abs() < 0.08 && y.rem_euclid(6.0) < 3.0 {
                return Ground::Marking;
            }
            if (dx.abs() - (ROAD_HALF - 0.35)).abs() < 0.08 {
                return Ground::Marking;
            }
        }
        return Ground::Road;
    }
    let near_a =
        (A_X_MIN..B_X + ROAD_HALF + SIDEWALK).contains(&x) && y.abs() < ROAD_HALF + SIDEWALK;
    let near_b =
        (x - B_X).abs() < ROAD_HALF + SIDEWALK && (-ROAD_HALF - SIDEWALK..B_Y_MAX).contains(&y);
    if near_a || near_b {
        Ground::Sidewalk
    } else {
        Ground::Lawn
    }
}

fn ground_albedo(seed: u64, kind: Ground, x: f64, y: f64) -> [f64; 3] {
    let fine = value_noise(seed ^ 11, x * 9.0, y * 9.0);
    let coarse = fbm(seed ^ 12, x * 0.7, y * 0.7);
    match kind {
        Ground::Marking => [228.0 + 10.0 * fine, 228.0 + 10.0 * fine, 215.0],
        Ground::Road => grey(55.0 + 22.0 * coarse + 14.0 * fine),
        Ground::Sidewalk => {
            // Paving slabs, 1.5 m, with dark joints.
            let joint = x.rem_euclid(1.5) < 0.05 || y.rem_euclid(1.5) < 0.05;
            let v = if joint {
                95.0
            } else {
                150.0 + 25.0 * coarse + 10.0 * fine
            };
            [v, v * 0.97, v * 0.92]
        }
        Ground::Lawn => [
            55.0 + 35.0 * coarse,
            105.0 + 50.0 * fine * coarse + 20.0 * coarse,
            40.0 + 15.0 * fine,
        ],
    }
}

fn facade_albedo(style: &FacadeStyle, p: DVec3, n: DVec3) -> [f64; 3] {
    if n.z.abs() > 0.5 {
        return grey(100.0);
    }
    // Horizontal coordinate along the facade.
    let s = if n.x.abs() > 0.5 { p.y } else { p.x };
    let z = p.z;
    let c = style.colour;
    // Brick-like variation and floor bands.
    let tone = 0.85 + 0.15 * fbm(style.seed, s * 1.3, z * 2.6);
    let band = (z.rem_euclid(style.floor) < 0.25) as u8 as f64;
    let mut col = c.map(|v| v * tone * (1.0 - 0.2 * band));
    // Windows: one per bay and floor, from the first floor up; a door on the ground floor.
    let bs = s.rem_euclid(style.bay);
    let fz = z.rem_euclid(style.floor);
    let floor_index = (z / style.floor).floor();
    let bay_index = (s / style.bay).floor();
    let in_x = (bs - (style.bay - style.window_w) * 0.5).abs() < style.window_w * 0.5 + 1e-9
        && bs > (style.bay - style.window_w) * 0.5;
    if floor_index >= 1.0 && in_x && fz > 0.9 && fz < 0.9 + style.window_h {
        let lit = unit(hash3(
            style.seed,
            bay_index as i64 as u64,
            floor_index as u64,
        )) < 0.2;
        let frame = bs - (style.bay - style.window_w) * 0.5 < 0.08
            || (style.bay + style.window_w) * 0.5 - bs < 0.08
            || fz - 0.9 < 0.08
            || 0.9 + style.window_h - fz < 0.08
            || (bs - style.bay * 0.5).abs() < 0.04;
        col = if frame {
            grey(215.0)
        } else if lit {
            [200.0, 180.0, 120.0]
        } else {
            let g = 0.6 + 0.4 * (fz - 0.9) / style.window_h;
            [40.0 * g + 10.0, 60.0 * g + 15.0, 85.0 * g + 25.0]
        };
    } else if floor_index < 1.0
        && bay_index as i64 % 4 == 1
        && (bs - style.bay * 0.5).abs() < 0.6
        && z < 2.2
    {
        col = [70.0, 45.0, 30.0]; // door
    }
    col
}

enum Side {
    North(f64),
    South(f64),
    West(f64),
    East(f64),
}

const PALETTE: [[f64; 3]; 6] = [
    [165.0, 80.0, 60.0],
    [205.0, 185.0, 150.0],
    [150.0, 150.0, 155.0],
    [225.0, 220.0, 210.0],
    [120.0, 135.0, 160.0],
    [185.0, 120.0, 85.0],
];

fn buildings_along(prims: &mut Vec<Prim>, rng: &mut Stream, from: f64, to: f64, side: Side) {
    let mut a = from;
    while a < to {
        let width = rng.uniform(9.0, 22.0).min(to - a);
        let depth = rng.uniform(8.0, 14.0);
        let height = rng.uniform(7.0, 22.0);
        let style = FacadeStyle {
            colour: PALETTE[(rng.next_u64() % PALETTE.len() as u64) as usize],
            seed: rng.next_u64(),
            window_w: rng.uniform(1.1, 1.9),
            window_h: rng.uniform(1.2, 1.9),
            bay: rng.uniform(2.6, 3.6),
            floor: rng.uniform(3.0, 3.6),
        };
        if width > 3.0 {
            let (min, max) = match side {
                Side::North(y) => (
                    DVec3::new(a, y, 0.0),
                    DVec3::new(a + width, y + depth, height),
                ),
                Side::South(y) => (
                    DVec3::new(a, y - depth, 0.0),
                    DVec3::new(a + width, y, height),
                ),
                Side::West(x) => (
                    DVec3::new(x - depth, a, 0.0),
                    DVec3::new(x, a + width, height),
                ),
                Side::East(x) => (
                    DVec3::new(x, a, 0.0),
                    DVec3::new(x + depth, a + width, height),
                ),
            };
            prims.push(Prim {
                shape: Shape::Box { min, max },
                material: Material::Facade(style),
            });
        }
        a += width + rng.uniform(0.5, 5.0);
    }
}

fn tree(prims: &mut Vec<Prim>, rng: &mut Stream, base: DVec3) {
    let trunk_h = rng.uniform(2.2, 3.5);
    prims.push(Prim {
        shape: Shape::Cylinder {
            base,
            radius: rng.uniform(0.15, 0.25),
            height: trunk_h + 0.8,
        },
        material: Material::Trunk,
    });
    let r = rng.uniform(1.3, 2.3);
    let seed = rng.next_u64();
    prims.push(Prim {
        shape: Shape::Sphere {
            centre: base + DVec3::Z * (trunk_h + r * 0.8),
            radius: r,
        },
        material: Material::Foliage(seed),
    });
    if rng.chance(0.6) {
        let off = DVec3::new(rng.uniform(-0.8, 0.8), rng.uniform(-0.8, 0.8), r * 0.6);
        prims.push(Prim {
            shape: Shape::Sphere {
                centre: base + DVec3::Z * (trunk_h + r * 0.8) + off,
                radius: r * 0.7,
            },
            material: Material::Foliage(seed ^ 1),
        });
    }
}

fn pole(prims: &mut Vec<Prim>, base: DVec3) {
    prims.push(Prim {
        shape: Shape::Cylinder {
            base,
            radius: 0.09,
            height: 6.0,
        },
        material: Material::Pole,
    });
    prims.push(Prim {
        shape: Shape::Box {
            min: base + DVec3::new(-0.25, -0.25, 6.0),
            max: base + DVec3::new(0.25, 0.25, 6.35),
        },
        material: Material::LampHead,
    });
}

fn car(prims: &mut Vec<Prim>, rng: &mut Stream, centre: DVec3, along_x: bool) {
    let colours = [
        [180.0, 30.0, 30.0],
        [30.0, 60.0, 150.0],
        [220.0, 220.0, 225.0],
        [40.0, 40.0, 45.0],
        [150.0, 150.0, 160.0],
        [200.0, 160.0, 40.0],
    ];
    let colour = colours[(rng.next_u64() % colours.len() as u64) as usize];
    let (len, wid) = (rng.uniform(4.0, 4.8), rng.uniform(1.7, 1.9));
    let (hx, hy) = if along_x {
        (len / 2.0, wid / 2.0)
    } else {
        (wid / 2.0, len / 2.0)
    };
    prims.push(Prim {
        shape: Shape::Box {
            min: centre + DVec3::new(-hx, -hy, 0.3),
            max: centre + DVec3::new(hx, hy, 1.05),
        },
        material: Material::CarBody(colour),
    });
    let (cx, cy) = if along_x {
        (hx * 0.55, hy * 0.9)
    } else {
        (hx * 0.9, hy * 0.55)
    };
    prims.push(Prim {
        shape: Shape::Box {
            min: centre + DVec3::new(-cx, -cy, 1.05),
            max: centre + DVec3::new(cx, cy, 1.5),
        },
        material: Material::CarGlass,
    });
    for (sx, sy) in [(-0.7, -1.0), (0.7, -1.0), (-0.7, 1.0), (0.7, 1.0)] {
        let (wx, wy) = if along_x {
            (sx * hx, sy * hy)
        } else {
            (sy * hx, sx * hy)
        };
        prims.push(Prim {
            shape: Shape::Cylinder {
                base: centre + DVec3::new(wx, wy, 0.0),
                radius: 0.32,
                height: 0.45,
            },
            material: Material::CarBody([25.0, 25.0, 25.0]),
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_ray_down_hits_the_ground_and_up_hits_nothing_or_a_roof() {
        let scene = Scene::campus(1);
        let hit = scene
            .intersect(DVec3::new(0.0, 0.0, 2.0), DVec3::NEG_Z, 100.0)
            .unwrap();
        assert_eq!(hit.prim, GROUND);
        assert!((hit.t - 2.0).abs() < 1e-12);
        // Looking north from the street centre hits a north-side building facade.
        let hit = scene.intersect(DVec3::new(0.0, 0.0, 2.0), DVec3::Y, 100.0);
        if let Some(h) = hit {
            assert!(h.point.y > ROAD_HALF, "hit at {:?}", h.point);
        }
    }

    #[test]
    fn the_tunnel_is_a_smooth_bore_with_open_ends_beyond_the_range() {
        let scene = Scene::tunnel(1);
        let o = DVec3::new(20.0, 0.0, 1.9);
        // Sideways and up: the lining, at its radius from the axis.
        for d in [DVec3::Y, DVec3::NEG_Y, DVec3::Z, DVec3::new(0.3, 0.8, 0.5)] {
            let hit = scene.intersect(o, d, 100.0).expect("the lining");
            let r = (hit.point.truncate().y.powi(2) + (hit.point.z - TUNNEL_AXIS_Z).powi(2)).sqrt();
            assert!((r - TUNNEL_RADIUS).abs() < 1e-9, "hit at radius {r}");
            assert!(
                hit.normal.dot(d) < 0.0,
                "the normal faces away from the ray"
            );
            assert_eq!(hit.normal.x, 0.0, "the wall has no slope along the axis");
        }
        // Down: the road.
        assert_eq!(
            scene.intersect(o, DVec3::NEG_Z, 100.0).unwrap().prim,
            GROUND
        );
        // Along the axis, level: nothing within the sensor's range either way.
        assert!(scene.intersect(o, DVec3::X, 100.0).is_none());
        assert!(scene.intersect(o, DVec3::NEG_X, 100.0).is_none());
        // The drive stays on the axis, inside the bore, for all its frames.
        let end = scene.rig_pose(SceneKind::Tunnel.max_frames() as i64 * 100_000_000);
        assert!(end.translation.x + 100.0 < TUNNEL_X.1 && TUNNEL_X.0 < -100.0);
        assert!(end.translation.y.abs() < 1e-12);
        // The road outside the bore is buried; the lining's samples are not.
        assert!(!scene.is_exposed(DVec3::new(10.0, 8.0, 0.0), DVec3::Z));
        assert!(scene.is_exposed(DVec3::new(10.0, 1.0, 0.0), DVec3::Z));
        let samples = scene.surface_samples(DVec3::new(20.0, 0.0, 0.0), 30.0, 1.0);
        assert!(samples.len() > 1000);
        for (p, _) in &samples {
            let r = (p.y.powi(2) + (p.z - TUNNEL_AXIS_Z).powi(2)).sqrt();
            // (a road sample at the foot of the wall may sit a probe's 2 cm out)
            assert!(
                p.z >= 0.0 && r <= TUNNEL_RADIUS + 0.02,
                "sample {p:?} outside the bore"
            );
        }
    }

    #[test]
    fn bvh_agrees_with_brute_force() {
        let scene = Scene::campus(7);
        let mut rng = Stream::new(3, 3);
        for _ in 0..2000 {
            let o = DVec3::new(
                rng.uniform(0.0, 50.0),
                rng.uniform(-4.0, 30.0),
                rng.uniform(0.5, 3.0),
            );
            let d = DVec3::new(
                rng.uniform(-1.0, 1.0),
                rng.uniform(-1.0, 1.0),
                rng.uniform(-0.5, 0.5),
            );
            let fast = scene.intersect(o, d, 200.0).map(|h| (h.prim, h.t));
            let mut slow: Option<(u32, f64)> = None;
            if d.z < 0.0 {
                let t = -o.z / d.z;
                if t < 200.0 {
                    slow = Some((GROUND, t));
                }
            }
            for (i, p) in scene.prims.iter().enumerate() {
                let lim = slow.map_or(200.0, |s| s.1);
                if let Some((t, _)) = intersect_shape(&p.shape, o, d, lim) {
                    slow = Some((i as u32, t));
                }
            }
            match (fast, slow) {
                (None, None) => {}
                (Some(a), Some(b)) => assert!((a.1 - b.1).abs() < 1e-9, "{a:?} vs {b:?}"),
                other => panic!("bvh and brute force disagree: {other:?}"),
            }
        }
    }
}
