//! Ray casting of the tabletop: a pinhole camera looking straight down at a table with boxes (blocks) and
//! open cylinders with a floor (bowls); Lambert shading with a specular touch, hard shadows from one
//! directional light, a procedural wood grain, a slight vignette and per-pixel noise.
//!
//! World frame: the table is the plane `z = 0`, `x` points along image columns, `y` along image rows and
//! `z` up towards the camera, which sits at `(0, 0, camera_height)`. A pixel's ray is
//! `(0, 0, H) + t · ((u − cx)/f, (v − cy)/f, −1)`, so the ray parameter `t` is the camera-frame depth.

use image::{GrayImage, Luma, Rgb, RgbImage};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::scene::Intrinsics;

const EPS: f32 = 1e-4;

/// The shape of one body, in its own frame (centred on the table at its position).
#[derive(Clone, Copy, Debug)]
pub(crate) enum Shape {
    /// A box of side `2·half` and height `height`, turned by `yaw` about the vertical axis.
    Block {
        half: f32,
        height: f32,
        cos: f32,
        sin: f32,
    },
    /// An open cylinder: outer radius, inner radius, rim height, inner floor height.
    Bowl {
        outer: f32,
        inner: f32,
        height: f32,
        floor: f32,
    },
}

impl Shape {
    /// The radius of the body's footprint circle on the table.
    pub(crate) fn footprint_radius(&self) -> f32 {
        match *self {
            Shape::Block { half, .. } => half * std::f32::consts::SQRT_2,
            Shape::Bowl { outer, .. } => outer,
        }
    }

    /// The body's height above the table.
    pub(crate) fn height(&self) -> f32 {
        match *self {
            Shape::Block { height, .. } | Shape::Bowl { height, .. } => height,
        }
    }
}

/// One body to render.
#[derive(Clone, Debug)]
pub(crate) struct Body {
    pub(crate) center: [f32; 2],
    pub(crate) shape: Shape,
    pub(crate) albedo: [f32; 3],
    pub(crate) instance_id: u8,
}

#[derive(Clone, Copy, Debug)]
struct Hit {
    t: f32,
    normal: [f32; 3],
    inside: bool,
}

impl Body {
    fn intersect(&self, o: [f32; 3], d: [f32; 3]) -> Option<Hit> {
        let (ox, oy) = (o[0] - self.center[0], o[1] - self.center[1]);
        match self.shape {
            Shape::Block {
                half,
                height,
                cos,
                sin,
            } => {
                // Into the block's frame (rotate by −yaw).
                let lo = [cos * ox + sin * oy, -sin * ox + cos * oy, o[2]];
                let ld = [cos * d[0] + sin * d[1], -sin * d[0] + cos * d[1], d[2]];
                let bounds = [(-half, half), (-half, half), (0.0, height)];
                let mut t_near = f32::NEG_INFINITY;
                let mut t_far = f32::INFINITY;
                let mut axis = 0usize;
                let mut sign = 1.0f32;
                for i in 0..3 {
                    let (lo_b, hi_b) = bounds[i];
                    if ld[i].abs() < 1e-9 {
                        if lo[i] < lo_b || lo[i] > hi_b {
                            return None;
                        }
                        continue;
                    }
                    let mut t1 = (lo_b - lo[i]) / ld[i];
                    let mut t2 = (hi_b - lo[i]) / ld[i];
                    let mut s = -1.0;
                    if t1 > t2 {
                        std::mem::swap(&mut t1, &mut t2);
                        s = 1.0;
                    }
                    if t1 > t_near {
                        t_near = t1;
                        axis = i;
                        sign = s;
                    }
                    t_far = t_far.min(t2);
                }
                if t_near > t_far || t_near < EPS {
                    return None;
                }
                let mut ln = [0.0f32; 3];
                ln[axis] = sign;
                let normal = [cos * ln[0] - sin * ln[1], sin * ln[0] + cos * ln[1], ln[2]];
                Some(Hit {
                    t: t_near,
                    normal,
                    inside: false,
                })
            }
            Shape::Bowl {
                outer,
                inner,
                height,
                floor,
            } => {
                let mut best: Option<Hit> = None;
                let mut consider = |hit: Hit| {
                    if hit.t > EPS && best.is_none_or(|b| hit.t < b.t) {
                        best = Some(hit);
                    }
                };
                let rho2 = |t: f32| {
                    let (x, y) = (ox + t * d[0], oy + t * d[1]);
                    x * x + y * y
                };
                if d[2].abs() > 1e-9 {
                    let up = if d[2] < 0.0 { 1.0 } else { -1.0 };
                    let t = (height - o[2]) / d[2];
                    let r2 = rho2(t);
                    if r2 >= inner * inner && r2 <= outer * outer {
                        consider(Hit {
                            t,
                            normal: [0.0, 0.0, up],
                            inside: false,
                        });
                    }
                    let t = (floor - o[2]) / d[2];
                    if rho2(t) <= inner * inner {
                        consider(Hit {
                            t,
                            normal: [0.0, 0.0, up],
                            inside: true,
                        });
                    }
                }
                let a = d[0] * d[0] + d[1] * d[1];
                if a > 1e-12 {
                    let b = 2.0 * (ox * d[0] + oy * d[1]);
                    let base = ox * ox + oy * oy;
                    // Outer wall, entering root.
                    let disc = b * b - 4.0 * a * (base - outer * outer);
                    if disc >= 0.0 {
                        let t = (-b - disc.sqrt()) / (2.0 * a);
                        let z = o[2] + t * d[2];
                        if (0.0..=height).contains(&z) {
                            let (x, y) = (ox + t * d[0], oy + t * d[1]);
                            consider(Hit {
                                t,
                                normal: [x / outer, y / outer, 0.0],
                                inside: false,
                            });
                        }
                    }
                    // Inner wall, seen from inside: the leaving root.
                    let disc = b * b - 4.0 * a * (base - inner * inner);
                    if disc >= 0.0 {
                        let t = (-b + disc.sqrt()) / (2.0 * a);
                        let z = o[2] + t * d[2];
                        if (floor..=height).contains(&z) {
                            let (x, y) = (ox + t * d[0], oy + t * d[1]);
                            consider(Hit {
                                t,
                                normal: [-x / inner, -y / inner, 0.0],
                                inside: true,
                            });
                        }
                    }
                }
                best
            }
        }
    }
}

/// Per-scene look: light, table tint and grain, noise.
#[derive(Clone, Debug)]
pub(crate) struct Look {
    /// Unit vector towards the light.
    pub(crate) light: [f32; 3],
    pub(crate) ambient: f32,
    pub(crate) table: [f32; 3],
    /// (frequency, phase, weight) of the grain sinusoids along the grain axis.
    pub(crate) grain: [(f32, f32, f32); 3],
    pub(crate) grain_angle: f32,
    /// Amplitude of the uniform per-pixel noise, in 0–255 units.
    pub(crate) noise: f32,
}

impl Look {
    pub(crate) fn sample(rng: &mut ChaCha8Rng, noise: f32) -> Look {
        let azimuth = rng.random_range(0.0..std::f32::consts::TAU);
        let elevation = rng.random_range(0.95f32..1.25);
        let (lx, ly) = (azimuth.cos(), azimuth.sin());
        let horizontal = elevation.cos();
        let light = normalize([lx * horizontal, ly * horizontal, elevation.sin()]);
        let wood = [
            rng.random_range(0.70..0.80),
            rng.random_range(0.56..0.64),
            rng.random_range(0.40..0.48),
        ];
        let mut grain = [(0.0, 0.0, 0.0); 3];
        for (i, g) in grain.iter_mut().enumerate() {
            *g = (
                rng.random_range(20.0..60.0) * (i as f32 + 1.0),
                rng.random_range(0.0..std::f32::consts::TAU),
                0.04 / (i as f32 + 1.0),
            );
        }
        Look {
            light,
            ambient: rng.random_range(0.35..0.45),
            table: wood,
            grain,
            grain_angle: rng.random_range(-0.3..0.3),
            noise,
        }
    }
}

/// The camera.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Camera {
    pub(crate) width: u32,
    pub(crate) height: u32,
    pub(crate) intrinsics: Intrinsics,
    /// Height of the camera above the table, metres.
    pub(crate) elevation: f32,
}

impl Camera {
    /// Pixel coordinates of the world point `(x, y, z)`.
    pub(crate) fn project(&self, p: [f32; 3]) -> [f32; 2] {
        let k = &self.intrinsics;
        let depth = self.elevation - p[2];
        [k.cx + k.fx * p[0] / depth, k.cy + k.fy * p[1] / depth]
    }

    fn ray(&self, u: f32, v: f32) -> [f32; 3] {
        let k = &self.intrinsics;
        [(u - k.cx) / k.fx, (v - k.cy) / k.fy, -1.0]
    }
}

/// What rendering produces.
pub(crate) struct Rendered {
    pub(crate) rgb: RgbImage,
    pub(crate) instances: GrayImage,
    pub(crate) depth: Vec<f32>,
}

struct Scene<'a> {
    camera: Camera,
    bodies: &'a [Body],
    /// Screen boxes (u0, v0, u1, v1) of the bodies.
    boxes: Vec<[f32; 4]>,
    look: &'a Look,
}

impl Scene<'_> {
    fn first_hit(&self, o: [f32; 3], d: [f32; 3], u: f32, v: f32) -> Option<(usize, Hit)> {
        let mut best: Option<(usize, Hit)> = None;
        for (i, body) in self.bodies.iter().enumerate() {
            let b = self.boxes[i];
            if u < b[0] || u > b[2] || v < b[1] || v > b[3] {
                continue;
            }
            if let Some(hit) = body.intersect(o, d)
                && best.is_none_or(|(_, h)| hit.t < h.t)
            {
                best = Some((i, hit));
            }
        }
        best
    }

    fn in_shadow(&self, p: [f32; 3]) -> bool {
        let l = self.look.light;
        self.bodies.iter().any(|body| {
            // Quick reject: the light ray's closest approach to the body's vertical axis.
            let r = body.shape.footprint_radius();
            let (dx, dy) = (body.center[0] - p[0], body.center[1] - p[1]);
            let horiz = (l[0] * l[0] + l[1] * l[1]).max(1e-12);
            let s = ((dx * l[0] + dy * l[1]) / horiz).max(0.0);
            let (cx, cy) = (
                p[0] + s * l[0] - body.center[0],
                p[1] + s * l[1] - body.center[1],
            );
            let reach = r + body.shape.height() * horiz.sqrt() / l[2].max(0.05);
            if cx * cx + cy * cy > reach * reach {
                return false;
            }
            body.intersect(p, l).is_some()
        })
    }

    fn table_shade(&self, x: f32, y: f32) -> [f32; 3] {
        let (c, s) = (self.look.grain_angle.cos(), self.look.grain_angle.sin());
        let along = c * x + s * y;
        let across = -s * x + c * y;
        let mut g = 1.0;
        for &(freq, phase, weight) in &self.look.grain {
            g += weight
                * (freq * across + 3.0 * (along * 2.0 + phase).sin() * weight * 10.0 + phase).sin();
        }
        let t = self.look.table;
        [t[0] * g, t[1] * g, t[2] * g]
    }

    /// Colour of one ray, in 0–1 per channel, plus what it hit and its depth.
    fn shade(&self, u: f32, v: f32) -> ([f32; 3], Option<usize>, f32) {
        let o = [0.0, 0.0, self.camera.elevation];
        let d = self.camera.ray(u, v);
        let l = self.look.light;
        let ambient = self.look.ambient;
        match self.first_hit(o, d, u, v) {
            Some((i, hit)) => {
                let body = &self.bodies[i];
                let p = add(o, scale(d, hit.t));
                let lit = !self.in_shadow(add(p, scale(hit.normal, 1e-3)));
                let diffuse = dot(hit.normal, l).max(0.0) * if lit { 1.0 } else { 0.0 };
                let shade = ambient + (1.0 - ambient) * diffuse;
                let shade = if hit.inside { shade * 0.72 } else { shade };
                // Blinn-Phong highlight with the viewer straight above.
                let view = normalize(scale(d, -1.0));
                let half = normalize(add(view, l));
                let spec = if lit && !hit.inside {
                    0.18 * dot(hit.normal, half).max(0.0).powi(40)
                } else {
                    0.0
                };
                let a = body.albedo;
                (
                    [
                        a[0] * shade + spec,
                        a[1] * shade + spec,
                        a[2] * shade + spec,
                    ],
                    Some(i),
                    hit.t,
                )
            }
            None => {
                let t = self.camera.elevation;
                let p = add(o, scale(d, t));
                let lit = !self.in_shadow(add(p, [0.0, 0.0, 1e-3]));
                let diffuse = l[2].max(0.0) * if lit { 1.0 } else { 0.0 };
                let shade = ambient + (1.0 - ambient) * diffuse;
                let c = self.table_shade(p[0], p[1]);
                ([c[0] * shade, c[1] * shade, c[2] * shade], None, t)
            }
        }
    }
}

/// Renders `bodies` with `camera` and `look`; `rng` drives the per-pixel noise (row-major order).
pub(crate) fn render(
    camera: Camera,
    bodies: &[Body],
    look: &Look,
    rng: &mut ChaCha8Rng,
) -> Rendered {
    let boxes = bodies
        .iter()
        .map(|b| {
            let r = b.shape.footprint_radius();
            let h = b.shape.height();
            let mut bx = [
                f32::INFINITY,
                f32::INFINITY,
                f32::NEG_INFINITY,
                f32::NEG_INFINITY,
            ];
            for z in [0.0, h] {
                for (sx, sy) in [(-1.0, -1.0), (-1.0, 1.0), (1.0, -1.0), (1.0, 1.0)] {
                    let q = camera.project([b.center[0] + sx * r, b.center[1] + sy * r, z]);
                    bx[0] = bx[0].min(q[0]);
                    bx[1] = bx[1].min(q[1]);
                    bx[2] = bx[2].max(q[0]);
                    bx[3] = bx[3].max(q[1]);
                }
            }
            [bx[0] - 1.0, bx[1] - 1.0, bx[2] + 1.0, bx[3] + 1.0]
        })
        .collect();
    let scene = Scene {
        camera,
        bodies,
        boxes,
        look,
    };
    let (w, h) = (camera.width, camera.height);
    let mut rgb = RgbImage::new(w, h);
    let mut instances = GrayImage::new(w, h);
    let mut depth = vec![0.0f32; w as usize * h as usize];
    let (half_w, half_h) = (w as f32 / 2.0, h as f32 / 2.0);
    let diagonal2 = half_w * half_w + half_h * half_h;
    for y in 0..h {
        for x in 0..w {
            let (u, v) = (x as f32 + 0.5, y as f32 + 0.5);
            let (centre, hit, t) = scene.shade(u, v);
            instances.put_pixel(x, y, Luma([hit.map_or(0, |i| bodies[i].instance_id)]));
            depth[y as usize * w as usize + x as usize] = t;
            let near_object = scene
                .boxes
                .iter()
                .any(|b| u >= b[0] && u <= b[2] && v >= b[1] && v <= b[3]);
            let colour = if near_object {
                // 2×2 supersampling where edges can be.
                let mut sum = [0.0f32; 3];
                for (dx, dy) in [(-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25)] {
                    let (c, _, _) = scene.shade(u + dx, v + dy);
                    for k in 0..3 {
                        sum[k] += c[k] / 4.0;
                    }
                }
                sum
            } else {
                centre
            };
            let r2 = ((u - half_w).powi(2) + (v - half_h).powi(2)) / diagonal2;
            let vignette = 1.0 - 0.18 * r2;
            let mut px = [0u8; 3];
            for k in 0..3 {
                let noise = if look.noise > 0.0 {
                    rng.random_range(-look.noise..=look.noise)
                } else {
                    0.0
                };
                px[k] = (colour[k] * vignette * 255.0 + noise)
                    .round()
                    .clamp(0.0, 255.0) as u8;
            }
            rgb.put_pixel(x, y, Rgb(px));
        }
    }
    Rendered {
        rgb,
        instances,
        depth,
    }
}

fn add(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

fn scale(a: [f32; 3], s: f32) -> [f32; 3] {
    [a[0] * s, a[1] * s, a[2] * s]
}

fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn normalize(a: [f32; 3]) -> [f32; 3] {
    let n = dot(a, a).sqrt().max(1e-12);
    scale(a, 1.0 / n)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_ray_straight_down_hits_the_top_of_a_block_at_its_height() {
        let body = Body {
            center: [0.0, 0.0],
            shape: Shape::Block {
                half: 0.025,
                height: 0.05,
                cos: 1.0,
                sin: 0.0,
            },
            albedo: [1.0; 3],
            instance_id: 1,
        };
        let hit = body.intersect([0.0, 0.0, 0.9], [0.0, 0.0, -1.0]).unwrap();
        assert!((hit.t - 0.85).abs() < 1e-5, "{}", hit.t);
        assert_eq!(hit.normal, [0.0, 0.0, 1.0]);
        assert!(body.intersect([0.1, 0.0, 0.9], [0.0, 0.0, -1.0]).is_none());
    }

    #[test]
    fn a_ray_into_a_bowl_hits_its_darker_floor_and_one_on_the_rim_hits_the_rim() {
        let body = Body {
            center: [0.0, 0.0],
            shape: Shape::Bowl {
                outer: 0.07,
                inner: 0.06,
                height: 0.05,
                floor: 0.01,
            },
            albedo: [1.0; 3],
            instance_id: 1,
        };
        let floor = body.intersect([0.0, 0.0, 0.9], [0.0, 0.0, -1.0]).unwrap();
        assert!((floor.t - 0.89).abs() < 1e-5 && floor.inside);
        let rim = body.intersect([0.065, 0.0, 0.9], [0.0, 0.0, -1.0]).unwrap();
        assert!((rim.t - 0.85).abs() < 1e-5 && !rim.inside);
        // A slanted ray entering the opening near the edge hits the inner wall.
        let wall = body
            .intersect([0.0, 0.0, 0.9], normalize([0.069, 0.0, -1.0]))
            .unwrap();
        assert!(wall.inside && wall.normal[0] < -0.99, "{wall:?}");
    }
}
