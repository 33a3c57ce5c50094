//! Software rendering of the two cameras: filled shapes, shading by height, drop shadows.
//!
//! The main camera is fixed in front of the table looking down at an angle, drawn as an
//! oblique projection (a point at height z appears `OBLIQUE * z` further up the image, so
//! height is visible); objects are painted far to near. The wrist camera looks straight down
//! from above the finger tips and turns with the gripper, so it zooms in as the gripper
//! descends. Both are upright (the "rotated_180" convention of the LIBERO conversions).

use crate::image::{ImageSize, RgbImage};
use crate::sim::world::{Object, Shape, World};

/// Image-space shift per unit height in the main view.
const OBLIQUE: f32 = 0.55;
/// The main view's table window: x in [-MARGIN, 1+MARGIN], y likewise (plus the oblique lift).
const MARGIN: f32 = 0.06;
/// Wrist camera height above the finger tips, and its half field of view (tan).
const WRIST_CAMERA_HEIGHT: f32 = 0.14;
const WRIST_HALF_FOV: f32 = 0.75;

const TABLE: [f32; 3] = [176.0, 140.0, 100.0];
const FLOOR: [f32; 3] = [70.0, 70.0, 78.0];
const STEEL: [f32; 3] = [150.0, 152.0, 160.0];
const DARK_STEEL: [f32; 3] = [60.0, 62.0, 70.0];

/// Renders the fixed main camera.
pub fn render_main(world: &World, size: ImageSize) -> RgbImage {
    let mut image = RgbImage::new(size);
    let view = MainView { size };
    for row in 0..size.height {
        for col in 0..size.width {
            let (x, y) = view.table_point(col, row, 0.0);
            image.set_pixel(col, row, to_rgb(table_color(x, y)));
        }
    }
    draw_shadows(world, &view, &mut image);
    // Painter's order: far (large y) first; the carried object and gripper last.
    let held = world.held();
    let mut order: Vec<usize> = (0..world.objects.len())
        .filter(|&i| Some(i) != held)
        .collect();
    order.sort_by(|&a, &b| world.objects[b].y.total_cmp(&world.objects[a].y));
    for index in order {
        draw_object_main(&world.objects[index], &view, &mut image);
    }
    if let Some(index) = held {
        draw_object_main(&world.objects[index], &view, &mut image);
    }
    draw_gripper_main(world, &view, &mut image);
    image
}

/// The 3-D table point `[x, y, z]` each main-view pixel shows, painted in the same order as
/// [`render_main`] (table, then objects far to near, the carried one last): the scene's
/// geometry as the main camera sees it, for the simulator's geometry teacher. The gripper
/// is left out, as VGGT's features describe the scene, not the robot's pose.
pub fn render_main_points(world: &World, size: ImageSize) -> Vec<[f32; 3]> {
    let view = MainView { size };
    let width = size.width as usize;
    let mut points = Vec::with_capacity(width * size.height as usize);
    for row in 0..size.height {
        for col in 0..size.width {
            let (x, y) = view.table_point(col, row, 0.0);
            points.push([x, y, 0.0]);
        }
    }
    let held = world.held();
    let mut order: Vec<usize> = (0..world.objects.len())
        .filter(|&i| Some(i) != held)
        .collect();
    order.sort_by(|&a, &b| world.objects[b].y.total_cmp(&world.objects[a].y));
    order.extend(held);
    for index in order {
        let object = &world.objects[index];
        let (c0, r0, c1, r1) =
            view.bounds(object.x, object.y, object.radius, object.z, object.top());
        for row in r0..r1 {
            for col in c0..c1 {
                let at = row as usize * width + col as usize;
                let (tx, ty) = view.table_point(col, row, object.top());
                if object.contains(tx, ty) {
                    points[at] = [tx, ty, object.top()];
                    continue;
                }
                // The front face, at the highest height that projects here.
                let steps = 6;
                if let Some(h) = (0..steps).rev().find_map(|k| {
                    let h = object.z + object.height * k as f32 / steps as f32;
                    let (sx, sy) = view.table_point(col, row, h);
                    object.contains(sx, sy).then_some((sx, sy, h))
                }) {
                    points[at] = [h.0, h.1, h.2];
                }
            }
        }
    }
    points
}

/// Renders the wrist camera.
pub fn render_wrist(world: &World, size: ImageSize) -> RgbImage {
    let gripper = &world.gripper;
    let camera_z = gripper.z + WRIST_CAMERA_HEIGHT;
    let (sin, cos) = gripper.yaw.sin_cos();
    // Topmost first, so the first hit along a pixel's ray is the visible surface.
    let mut order: Vec<&Object> = world.objects.iter().collect();
    order.sort_by(|a, b| b.top().total_cmp(&a.top()));
    let mut image = RgbImage::new(size);
    for row in 0..size.height {
        for col in 0..size.width {
            let a = ((col as f32 + 0.5) / size.width as f32 * 2.0 - 1.0) * WRIST_HALF_FOV;
            let b = (1.0 - (row as f32 + 0.5) / size.height as f32 * 2.0) * WRIST_HALF_FOV;
            let (dx, dy) = (a * cos - b * sin, a * sin + b * cos);
            let at = |h: f32| {
                let depth = (camera_z - h).max(0.0);
                (gripper.x + dx * depth, gripper.y + dy * depth)
            };
            let mut color = None;
            for object in &order {
                if object.top() >= camera_z {
                    continue;
                }
                let (x, y) = at(object.top());
                if object.contains(x, y) {
                    color = Some(surface_color(object, x, y, object.top()));
                    break;
                }
            }
            let color = color.unwrap_or_else(|| {
                let (x, y) = at(0.0);
                table_color(x, y)
            });
            image.set_pixel(col, row, to_rgb(color));
        }
    }
    draw_fingers_wrist(world, size, &mut image);
    image
}

struct MainView {
    size: ImageSize,
}

impl MainView {
    /// The table point seen at pixel (col, row) on the plane at height `h`.
    fn table_point(&self, col: u32, row: u32, h: f32) -> (f32, f32) {
        let span = 1.0 + 2.0 * MARGIN;
        let x = -MARGIN + (col as f32 + 0.5) / self.size.width as f32 * span;
        let y_screen = 1.0 + MARGIN + OBLIQUE * 0.25
            - (row as f32 + 0.5) / self.size.height as f32 * (span + OBLIQUE * 0.25);
        (x, y_screen - OBLIQUE * h)
    }

    /// Pixel bounds (col0, row0, col1, row1) covering a disc of radius r at (x, y) over
    /// heights [z0, z1].
    fn bounds(&self, x: f32, y: f32, r: f32, z0: f32, z1: f32) -> (u32, u32, u32, u32) {
        let span = 1.0 + 2.0 * MARGIN;
        let span_y = span + OBLIQUE * 0.25;
        let to_col = |x: f32| (x + MARGIN) / span * self.size.width as f32;
        let to_row =
            |y: f32| (1.0 + MARGIN + OBLIQUE * 0.25 - y) / span_y * self.size.height as f32;
        let clamp_w = |v: f32| v.clamp(0.0, self.size.width as f32) as u32;
        let clamp_h = |v: f32| v.clamp(0.0, self.size.height as f32) as u32;
        (
            clamp_w(to_col(x - r) - 1.0),
            clamp_h(to_row(y + r + OBLIQUE * z1) - 1.0),
            clamp_w(to_col(x + r) + 2.0),
            clamp_h(to_row(y - r + OBLIQUE * z0) + 2.0),
        )
    }
}

fn draw_shadows(world: &World, view: &MainView, image: &mut RgbImage) {
    // Light from the upper left: a shadow moves right and down as its caster rises.
    let mut casters: Vec<(f32, f32, f32, Option<&Object>)> = world
        .objects
        .iter()
        .map(|o| (o.x, o.y, o.top(), Some(o)))
        .collect();
    let gripper = &world.gripper;
    casters.push((gripper.x, gripper.y, gripper.z + 0.08, None));
    for (x, y, top, object) in casters {
        let (sx, sy) = (x + 0.25 * top, y - 0.25 * top);
        let r = object.map_or(0.03, |o| o.radius);
        let (c0, r0, c1, r1) = view.bounds(sx, sy, r, 0.0, 0.0);
        for row in r0..r1 {
            for col in c0..c1 {
                let (px, py) = view.table_point(col, row, 0.0);
                let inside = match object {
                    Some(o) => o.contains(px - sx + o.x, py - sy + o.y),
                    None => (px - sx).hypot(py - sy) < r,
                };
                if inside && (0.0..=1.0).contains(&px) && (0.0..=1.0).contains(&py) {
                    let [red, green, blue] = image.pixel(col, row);
                    image.set_pixel(col, row, [red / 3 * 2, green / 3 * 2, blue / 3 * 2]);
                }
            }
        }
    }
}

fn draw_object_main(object: &Object, view: &MainView, image: &mut RgbImage) {
    let (c0, r0, c1, r1) = view.bounds(object.x, object.y, object.radius, object.z, object.top());
    let steps = 6;
    for row in r0..r1 {
        for col in c0..c1 {
            let (tx, ty) = view.table_point(col, row, object.top());
            if object.contains(tx, ty) {
                image.set_pixel(
                    col,
                    row,
                    to_rgb(surface_color(object, tx, ty, object.top())),
                );
                continue;
            }
            // The front face: some height between bottom and top projects here.
            let side = (0..steps).any(|k| {
                let h = object.z + object.height * k as f32 / steps as f32;
                let (sx, sy) = view.table_point(col, row, h);
                object.contains(sx, sy)
            });
            if side {
                let base = object.color.rgb();
                image.set_pixel(col, row, to_rgb(base.map(|v| v * 0.62)));
            }
        }
    }
}

fn draw_gripper_main(world: &World, view: &MainView, image: &mut RgbImage) {
    let gripper = &world.gripper;
    let (sin, cos) = gripper.yaw.sin_cos();
    let spread = 0.012 + 0.028 * gripper.opening;
    // Two fingers (small boxes from the tips up), then the wrist body above them.
    for side in [-1.0f32, 1.0] {
        let fx = gripper.x + side * spread * cos;
        let fy = gripper.y + side * spread * sin;
        let finger = Object {
            shape: Shape::Cube,
            color: crate::sim::world::Color::White,
            x: fx,
            y: fy,
            z: gripper.z,
            yaw: gripper.yaw,
            radius: 0.008,
            height: 0.06,
        };
        fill_solid(&finger, view, image, STEEL);
    }
    let body = Object {
        shape: Shape::Cylinder,
        color: crate::sim::world::Color::White,
        x: gripper.x,
        y: gripper.y,
        z: gripper.z + 0.06,
        yaw: gripper.yaw,
        radius: 0.03,
        height: 0.03,
    };
    fill_solid(&body, view, image, DARK_STEEL);
}

fn fill_solid(part: &Object, view: &MainView, image: &mut RgbImage, color: [f32; 3]) {
    let (c0, r0, c1, r1) = view.bounds(part.x, part.y, part.radius, part.z, part.top());
    for row in r0..r1 {
        for col in c0..c1 {
            for k in 0..=4 {
                let h = part.z + part.height * k as f32 / 4.0;
                let (x, y) = view.table_point(col, row, h);
                if part.contains(x, y) {
                    let shade = 0.8 + 0.2 * k as f32 / 4.0;
                    image.set_pixel(col, row, to_rgb(color.map(|v| v * shade)));
                    break;
                }
            }
        }
    }
}

fn draw_fingers_wrist(world: &World, size: ImageSize, image: &mut RgbImage) {
    // The fingers hang below the camera: two bars from the bottom edge whose gap follows the
    // opening, fixed in the image because the camera turns with them.
    let w = size.width as f32;
    let h = size.height as f32;
    let gap = (0.08 + 0.22 * world.gripper.opening) * w;
    let finger_width = 0.07 * w;
    for side in [-1.0f32, 1.0] {
        let center = w / 2.0 + side * (gap / 2.0 + finger_width / 2.0);
        let x0 = (center - finger_width / 2.0).max(0.0) as u32;
        let x1 = ((center + finger_width / 2.0) as u32).min(size.width);
        let y0 = (0.62 * h) as u32;
        for row in y0..size.height {
            for col in x0..x1 {
                let shade = 0.75 + 0.25 * (row - y0) as f32 / (h - y0 as f32).max(1.0);
                image.set_pixel(col, row, to_rgb(STEEL.map(|v| v * shade)));
            }
        }
    }
}

/// The colour of an object's top surface at a table point.
fn surface_color(object: &Object, x: f32, y: f32, top: f32) -> [f32; 3] {
    let base = object.color.rgb();
    let brightness = 0.85 + 0.6 * top;
    let mut color = base.map(|v| v * brightness);
    if matches!(object.shape, Shape::Bowl | Shape::Basket) {
        // The inside of a container is darker than its rim.
        let inner = Object {
            radius: object.radius * 0.78,
            ..object.clone()
        };
        if inner.contains(x, y) {
            color = color.map(|v| v * 0.7);
        }
    }
    if object.shape == Shape::Basket {
        // Weave pattern.
        if ((x * 90.0).floor() as i32 + (y * 90.0).floor() as i32) % 2 == 0 {
            color = color.map(|v| v * 0.88);
        }
    }
    color
}

/// Wood-coloured table with faint grain, darker floor outside it.
fn table_color(x: f32, y: f32) -> [f32; 3] {
    if !(0.0..=1.0).contains(&x) || !(0.0..=1.0).contains(&y) {
        return FLOOR;
    }
    let grain = 0.94 + 0.06 * ((y * 60.0 + (x * 7.0).sin() * 2.0).sin());
    let vignette = 1.0 - 0.1 * ((x - 0.5).powi(2) + (y - 0.5).powi(2));
    TABLE.map(|v| v * grain * vignette)
}

fn to_rgb(color: [f32; 3]) -> [u8; 3] {
    color.map(|v| v.round().clamp(0.0, 255.0) as u8)
}
