//! Calibrated camera models from ROS `sensor_msgs/CameraInfo`: pinhole intrinsics with OpenCV's
//! `plumb_bob`, `rational_polynomial` and `equidistant` (fisheye) distortion applied when
//! projecting, the valid domain of each distortion polynomial, and image crops and resizes folded
//! into the intrinsics (so labels match e.g. the 224×224 centre square the model sees).
//!
//! # Pixel convention
//! fram's pixels are continuous with pixel i covering [i, i+1) (`DESIGN.md`); OpenCV and ROS put
//! the *centre* of pixel i at coordinate i, so pixel i covers [i − ½, i + ½). Hence
//!
//! `continuous = OpenCV + 0.5`,
//!
//! and a [`CameraModel`] stores its K in the continuous convention: `cx = K_ros[2] + 0.5`,
//! `cy = K_ros[5] + 0.5`, `fx`, `fy` unchanged. The principal point of a ROS K therefore projects
//! to `(cx_ros + 0.5, cy_ros + 0.5)`. [`CameraModel::opencv_k`] gives the ROS/OpenCV K back.
//!
//! # Crop and resize
//! Distortion acts on normalised camera coordinates, so neither changes it; only K changes.
//! - Crop at integer offset (x0, y0): new pixel j is old pixel j + x0 in either convention, so
//!   `c' = c − x0`: `cx' = cx − x0`, `cy' = cy − y0`, `fx`, `fy` unchanged.
//! - Resize W×H → W'×H' with the image edges aligned (what `cv2.resize`, PIL, the `image` crate
//!   and `F.interpolate(align_corners=False)` do): continuous coordinates scale,
//!   `c' = s·c` with `s_x = W'/W`, `s_y = H'/H`, so `fx' = s_x fx`, `cx' = s_x cx` (continuous).
//!   In the OpenCV convention the same map is `o' = s(o + ½) − ½`, i.e.
//!   `cx_ros' = s·(cx_ros + ½) − ½` — *not* `s·cx_ros`, which is off by (s − 1)/2 pixels
//!   (≈ −0.4 px for 1080 → 224).
//!
//! # Validity
//! A point is invalid when its depth z ≤ `d_min` or when it lies outside the distortion model's
//! monotonic domain: for `plumb_bob`/`rational_polynomial` the distorted radius r_d(r) of the
//! undistorted normalised radius r = ‖(X, Y)‖/Z increases only up to some r_max, beyond which
//! points fold back into the image; for `equidistant` θ_d(θ) increases up to θ_max ≤ π/2.
//! r_max / θ_max are found numerically at construction. The far-off-axis rule of
//! `camera::Validity` is separate and still applies.
use nalgebra::{Matrix3, Vector3};
use std::cmp::Ordering;
use std::f64::consts::FRAC_PI_2;

/// Errors building a camera model.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CameraModelError {
    #[error(
        "unknown distortion model '{0}' (supported: plumb_bob, rational_polynomial, \
         equidistant, fisheye)"
    )]
    UnknownModel(String),
    #[error("distortion model '{model}' expects {expected} coefficients in D, got {got}")]
    WrongCoefficientCount {
        model: String,
        expected: &'static str,
        got: usize,
    },
    #[error("distortion coefficient D[{index}] = {value} is not finite")]
    NonFiniteCoefficient { index: usize, value: f64 },
    #[error("camera matrix K = {k:?} is not usable: {reason}")]
    BadIntrinsics { k: [f64; 9], reason: &'static str },
    #[error("image size {width}×{height} is empty")]
    EmptyImage { width: usize, height: usize },
    #[error("crop {w}×{h} at ({x0}, {y0}) does not fit in the {width}×{height} image")]
    CropOutside {
        x0: usize,
        y0: usize,
        w: usize,
        h: usize,
        width: usize,
        height: usize,
    },
}

/// Lens distortion, OpenCV's formulas, ROS's names. Coefficients act on normalised coordinates
/// (x, y) = (X/Z, Y/Z).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Distortion {
    /// Ideal pinhole.
    None,
    /// OpenCV's default 5-parameter model (ROS `plumb_bob`, D = [k1, k2, p1, p2, k3]).
    PlumbBob {
        k1: f64,
        k2: f64,
        p1: f64,
        p2: f64,
        k3: f64,
    },
    /// OpenCV's 8-parameter rational model (ROS `rational_polynomial`,
    /// D = [k1, k2, p1, p2, k3, k4, k5, k6]).
    RationalPolynomial {
        k1: f64,
        k2: f64,
        k3: f64,
        k4: f64,
        k5: f64,
        k6: f64,
        p1: f64,
        p2: f64,
    },
    /// OpenCV's fisheye model (ROS `equidistant`, D = [k1, k2, k3, k4]):
    /// θ = atan(r), θ_d = θ(1 + k1θ² + k2θ⁴ + k3θ⁶ + k4θ⁸), (x', y') = (θ_d / r)·(x, y).
    /// With all k = 0 it is the equidistant projection r_d = θ, not the pinhole.
    Equidistant { k1: f64, k2: f64, k3: f64, k4: f64 },
}

impl Distortion {
    /// From a CameraInfo's `distortion_model` and `d`. `plumb_bob` takes 4 or 5 entries
    /// (missing k3 = 0), `rational_polynomial` 5 or 8 (missing k4…k6 = 0), `equidistant` /
    /// `fisheye` exactly 4. An empty D, or an all-zero D for the polynomial models, is
    /// [`Distortion::None`]; so is an empty model name with an empty or all-zero D (an
    /// uncalibrated driver).
    pub fn from_ros(model: &str, d: &[f64]) -> Result<Self, CameraModelError> {
        if let Some((index, &value)) = d.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(CameraModelError::NonFiniteCoefficient { index, value });
        }
        let all_zero = d.iter().all(|&v| v == 0.0);
        let count = |expected: &'static str| CameraModelError::WrongCoefficientCount {
            model: model.to_string(),
            expected,
            got: d.len(),
        };
        let at = |i: usize| d.get(i).copied().unwrap_or(0.0);
        match model {
            "plumb_bob" | "rational_polynomial" | "" if all_zero => Ok(Distortion::None),
            "plumb_bob" => match d.len() {
                4 | 5 => Ok(Distortion::PlumbBob {
                    k1: at(0),
                    k2: at(1),
                    p1: at(2),
                    p2: at(3),
                    k3: at(4),
                }),
                _ => Err(count("4 or 5")),
            },
            "rational_polynomial" => match d.len() {
                5 | 8 => Ok(Distortion::RationalPolynomial {
                    k1: at(0),
                    k2: at(1),
                    p1: at(2),
                    p2: at(3),
                    k3: at(4),
                    k4: at(5),
                    k5: at(6),
                    k6: at(7),
                }),
                _ => Err(count("5 or 8")),
            },
            "equidistant" | "fisheye" => match d {
                [] => Ok(Distortion::None),
                &[k1, k2, k3, k4] => Ok(Distortion::Equidistant { k1, k2, k3, k4 }),
                _ => Err(count("4")),
            },
            other => Err(CameraModelError::UnknownModel(other.to_string())),
        }
    }

    /// Distorted normalised coordinates of the ray through camera point (X, Y, Z), or `None`
    /// when `Z = 0` for the polynomial models.
    fn apply(&self, p: &Vector3<f64>) -> Option<(f64, f64)> {
        if let Distortion::Equidistant { k1, k2, k3, k4 } = *self {
            // (θ_d / r)·(X/Z) = θ_d · X/ρ with ρ = ‖(X, Y)‖, θ = atan2(ρ, Z): the same as OpenCV's
            // for Z > 0, without dividing by Z.
            let rho = (p.x * p.x + p.y * p.y).sqrt();
            if rho == 0.0 {
                return Some((0.0, 0.0));
            }
            let th = rho.atan2(p.z);
            let t2 = th * th;
            let th_d = th * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))));
            return Some((th_d * p.x / rho, th_d * p.y / rho));
        }
        if p.z == 0.0 {
            return None;
        }
        let (x, y) = (p.x / p.z, p.y / p.z);
        let Some(BrownConrady {
            num,
            den,
            tangential: [p1, p2],
        }) = self.brown_conrady()
        else {
            return Some((x, y)); // Distortion::None (Equidistant is handled above)
        };
        let r2 = x * x + y * y;
        let radial = match den {
            None => radial_poly(num, r2).0,
            Some(den) => radial_poly(num, r2).0 / radial_poly(den, r2).0,
        };
        let xy = x * y;
        Some((
            x * radial + 2.0 * p1 * xy + p2 * (r2 + 2.0 * x * x),
            y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * xy,
        ))
    }

    /// The plumb-bob and rational models as one; `None` for the other models.
    fn brown_conrady(&self) -> Option<BrownConrady> {
        match *self {
            Distortion::PlumbBob { k1, k2, p1, p2, k3 } => Some(BrownConrady {
                num: [k1, k2, k3],
                den: None,
                tangential: [p1, p2],
            }),
            Distortion::RationalPolynomial {
                k1,
                k2,
                k3,
                k4,
                k5,
                k6,
                p1,
                p2,
            } => Some(BrownConrady {
                num: [k1, k2, k3],
                den: Some([k4, k5, k6]),
                tangential: [p1, p2],
            }),
            Distortion::None | Distortion::Equidistant { .. } => None,
        }
    }
}

/// A Brown–Conrady model: the radial factor N(r²)/D(r²) with N, D the [`radial_poly`] of `num`,
/// `den` (plumb bob: no denominator), then the tangential terms `[p1, p2]`.
struct BrownConrady {
    num: [f64; 3],
    den: Option<[f64; 3]>,
    tangential: [f64; 2],
}

/// `1 + s·(a + s·(b + s·c))` and its derivative d/ds: the radial polynomials of the Brown–Conrady
/// models, in s = r².
fn radial_poly([a, b, c]: [f64; 3], s: f64) -> (f64, f64) {
    (
        1.0 + s * (a + s * (b + s * c)),
        a + s * (2.0 * b + 3.0 * s * c),
    )
}

/// Undistorted radii r = tan(angle) searched for a fold (polynomial models) go up to this bound
/// (≈ 89.4° off axis); a model that never folds before it is valid up to it.
const R_SEARCH_BOUND: f64 = 100.0;
/// Grid steps of the fold search, uniform in the angle from the optical axis (≈ 0.0045° each).
const SEARCH_STEPS: usize = 20_000;

/// The first x in (0, upper] where `g(x) ≤ 0` (or is not finite), refined by bisection; `None`
/// when g stays positive. A fold narrower than `upper / SEARCH_STEPS` can be missed.
fn first_non_positive(g: impl Fn(f64) -> f64, upper: f64) -> Option<f64> {
    let bad = |x: f64| {
        let v = g(x);
        !v.is_finite() || v <= 0.0
    };
    let step = upper / SEARCH_STEPS as f64;
    let i = (1..=SEARCH_STEPS).find(|&i| bad(i as f64 * step))?;
    let (mut lo, mut hi) = ((i - 1) as f64 * step, i as f64 * step);
    for _ in 0..80 {
        let mid = 0.5 * (lo + hi);
        if bad(mid) {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    Some(hi)
}

/// The monotonic domain of a distortion model as the largest valid angle from the optical axis
/// (radians, ≤ π/2).
fn max_angle_of(d: &Distortion) -> f64 {
    if let Some(BrownConrady { num, den, .. }) = d.brown_conrady() {
        return match den {
            None => radial_fold(&|s| radial_poly(num, s), &|_| (1.0, 0.0)),
            Some(den) => radial_fold(&|s| radial_poly(num, s), &|s| radial_poly(den, s)),
        };
    }
    match *d {
        Distortion::Equidistant { k1, k2, k3, k4 } => {
            // dθ_d/dθ = 1 + 3k1θ² + 5k2θ⁴ + 7k3θ⁶ + 9k4θ⁸.
            let g = |t: f64| {
                let t2 = t * t;
                1.0 + t2 * (3.0 * k1 + t2 * (5.0 * k2 + t2 * (7.0 * k3 + t2 * 9.0 * k4)))
            };
            first_non_positive(g, FRAC_PI_2).unwrap_or(FRAC_PI_2)
        }
        // Distortion::None; the Brown–Conrady models are handled above.
        _ => FRAC_PI_2,
    }
}

/// Fold of r_d(r) = r·N(s)/D(s), s = r²; `num`/`den` give (value, d/ds) at s.
/// dr_d/dr = [N·D + 2s(N'·D − N·D')] / D², so with D > 0 its sign is that of the bracket; a
/// denominator reaching 0 also ends the domain.
fn radial_fold(num: &dyn Fn(f64) -> (f64, f64), den: &dyn Fn(f64) -> (f64, f64)) -> f64 {
    let g = |r: f64| {
        let s = r * r;
        let (n, dn) = num(s);
        let (d, dd) = den(s);
        if d > 0.0 {
            n * d + 2.0 * s * (dn * d - n * dd)
        } else {
            -1.0
        }
    };
    // Searched in the angle φ = atan(r), so the grid is equally fine near and far off axis.
    let bound = R_SEARCH_BOUND.atan();
    first_non_positive(|phi| g(phi.tan()), bound).unwrap_or(bound)
}

/// Why a projected point is not usable.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Invalid {
    /// Depth z ≤ d_min (includes points behind the camera).
    TooClose,
    /// Outside the distortion model's monotonic domain (would fold back into the image).
    OutsideDistortionDomain,
}

/// One projected point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Projected {
    /// Continuous pixel column (pixel i covers [i, i+1)).
    pub x: f64,
    /// Continuous pixel row.
    pub y: f64,
    /// Normalised u = 2x/W − 1 (`grid_sample(align_corners=False)`).
    pub u: f64,
    /// Normalised v = 2y/H − 1.
    pub v: f64,
    /// Depth z in the camera frame (m).
    pub depth: f64,
    /// `None` when valid. Invalid points still carry finite but meaningless coordinates
    /// (so a masked loss never sees NaN).
    pub invalid: Option<Invalid>,
}

impl Projected {
    pub fn is_valid(&self) -> bool {
        self.invalid.is_none()
    }
}

/// A calibrated camera: intrinsics in the continuous pixel convention (see the module docs),
/// distortion, and the distortion's valid domain.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraModel {
    width: usize,
    height: usize,
    k: Matrix3<f64>,
    distortion: Distortion,
    /// Largest valid angle between a ray and the optical axis (radians, ≤ π/2).
    max_angle: f64,
}

impl CameraModel {
    /// From a K in the *continuous* convention (`cx`, `cy` = OpenCV's + 0.5).
    pub fn new(
        width: usize,
        height: usize,
        k: Matrix3<f64>,
        distortion: Distortion,
    ) -> Result<Self, CameraModelError> {
        if width == 0 || height == 0 {
            return Err(CameraModelError::EmptyImage { width, height });
        }
        let arr: [f64; 9] = std::array::from_fn(|i| k[(i / 3, i % 3)]);
        let bad = |reason| Err(CameraModelError::BadIntrinsics { k: arr, reason });
        if !arr.iter().all(|v| v.is_finite()) {
            return bad("non-finite entry");
        }
        if k[(0, 0)] == 0.0 && k[(1, 1)] == 0.0 {
            return bad("fx = fy = 0 (an uncalibrated camera publishes an all-zero K)");
        }
        if !(k[(0, 0)] > 0.0 && k[(1, 1)] > 0.0) {
            return bad("fx and fy must be positive");
        }
        if k[(0, 1)] != 0.0 {
            return bad("skew is not supported");
        }
        if k[(1, 0)] != 0.0 || k[(2, 0)] != 0.0 || k[(2, 1)] != 0.0 || k[(2, 2)] != 1.0 {
            return bad("expected the form [fx 0 cx; 0 fy cy; 0 0 1]");
        }
        Ok(Self {
            width,
            height,
            k,
            distortion,
            max_angle: max_angle_of(&distortion),
        })
    }

    /// From an OpenCV/ROS K (pixel centres at integer coordinates).
    pub fn from_opencv(
        width: usize,
        height: usize,
        k_opencv: Matrix3<f64>,
        distortion: Distortion,
    ) -> Result<Self, CameraModelError> {
        let mut k = k_opencv;
        k[(0, 2)] += 0.5;
        k[(1, 2)] += 0.5;
        Self::new(width, height, k, distortion)
    }

    /// From the fields of a `sensor_msgs/CameraInfo`: `width`, `height`, `distortion_model`,
    /// `d` and the row-major `k`. Binning and ROI are not applied (fold them in with
    /// [`Self::crop`] / [`Self::resize`] if a driver sets them).
    pub fn from_camera_info(
        width: usize,
        height: usize,
        distortion_model: &str,
        d: &[f64],
        k: &[f64; 9],
    ) -> Result<Self, CameraModelError> {
        let distortion = Distortion::from_ros(distortion_model, d)?;
        Self::from_opencv(width, height, Matrix3::from_row_slice(k), distortion)
    }

    pub fn width(&self) -> usize {
        self.width
    }

    pub fn height(&self) -> usize {
        self.height
    }

    /// K in the continuous pixel convention.
    pub fn k(&self) -> &Matrix3<f64> {
        &self.k
    }

    /// K in the OpenCV/ROS convention (cx, cy − 0.5).
    pub fn opencv_k(&self) -> Matrix3<f64> {
        let mut k = self.k;
        k[(0, 2)] -= 0.5;
        k[(1, 2)] -= 0.5;
        k
    }

    pub fn distortion(&self) -> &Distortion {
        &self.distortion
    }

    /// Largest valid angle (radians) between a ray and the optical axis allowed by the
    /// distortion model's monotonic domain; π/2 when the model never folds.
    pub fn max_angle(&self) -> f64 {
        self.max_angle
    }

    /// The same bound as a maximum undistorted normalised radius r = tan(angle) (∞ at π/2).
    pub fn max_undistorted_radius(&self) -> f64 {
        if self.max_angle >= FRAC_PI_2 {
            f64::INFINITY
        } else {
            self.max_angle.tan()
        }
    }

    /// Continuous pixel → normalised `grid_sample(align_corners=False)` coordinates.
    pub fn normalised(&self, x: f64, y: f64) -> (f64, f64) {
        (
            2.0 * x / self.width as f64 - 1.0,
            2.0 * y / self.height as f64 - 1.0,
        )
    }

    /// Project a point in the OpenCV camera frame (x right, y down, z forward).
    pub fn project(&self, p: &Vector3<f64>, d_min: f64) -> Projected {
        let (fx, fy, cx, cy) = (
            self.k[(0, 0)],
            self.k[(1, 1)],
            self.k[(0, 2)],
            self.k[(1, 2)],
        );
        let distorted = self
            .distortion
            .apply(p)
            .map(|(xd, yd)| (fx * xd + cx, fy * yd + cy))
            .filter(|(x, y)| x.is_finite() && y.is_finite());
        let (x, y) = distorted.unwrap_or((cx, cy));
        let theta = (p.x * p.x + p.y * p.y).sqrt().atan2(p.z);
        let invalid = if p.z.partial_cmp(&d_min) != Some(Ordering::Greater) || !p.z.is_finite() {
            Some(Invalid::TooClose)
        } else if theta.partial_cmp(&self.max_angle) != Some(Ordering::Less) || distorted.is_none()
        {
            Some(Invalid::OutsideDistortionDomain)
        } else {
            None
        };
        let (u, v) = self.normalised(x, y);
        Projected {
            x,
            y,
            u,
            v,
            depth: p.z,
            invalid,
        }
    }

    /// The model of the `w`×`h` sub-image whose top-left pixel is (x0, y0).
    pub fn crop(&self, x0: usize, y0: usize, w: usize, h: usize) -> Result<Self, CameraModelError> {
        let fits = |o: usize, n: usize, total: usize| o.checked_add(n).is_some_and(|e| e <= total);
        if w == 0 || h == 0 || !fits(x0, w, self.width) || !fits(y0, h, self.height) {
            return Err(CameraModelError::CropOutside {
                x0,
                y0,
                w,
                h,
                width: self.width,
                height: self.height,
            });
        }
        let mut k = self.k;
        k[(0, 2)] -= x0 as f64;
        k[(1, 2)] -= y0 as f64;
        Ok(Self {
            width: w,
            height: h,
            k,
            ..*self
        })
    }

    /// The model of the image resized (edges aligned) to `new_w`×`new_h`.
    pub fn resize(&self, new_w: usize, new_h: usize) -> Result<Self, CameraModelError> {
        if new_w == 0 || new_h == 0 {
            return Err(CameraModelError::EmptyImage {
                width: new_w,
                height: new_h,
            });
        }
        let sx = new_w as f64 / self.width as f64;
        let sy = new_h as f64 / self.height as f64;
        let mut k = self.k;
        // Continuous coordinates scale: c' = s·c, so fx, cx scale by s_x and fy, cy by s_y.
        k[(0, 0)] *= sx;
        k[(0, 2)] *= sx;
        k[(1, 1)] *= sy;
        k[(1, 2)] *= sy;
        Ok(Self {
            width: new_w,
            height: new_h,
            k,
            ..*self
        })
    }

    /// The centre-square crop offsets `(x0, y0, side)`: side = min(W, H), x0 = (W − side)/2 and
    /// y0 = (H − side)/2 rounded down (1920×1080 → (420, 0, 1080)). Image code must crop the same.
    pub fn centre_square_crop(&self) -> (usize, usize, usize) {
        let side = self.width.min(self.height);
        ((self.width - side) / 2, (self.height - side) / 2, side)
    }

    /// Centre-square crop then resize to `size`×`size` (e.g. a 1920×1080 GoPro frame → 224×224).
    pub fn centre_square(&self, size: usize) -> Result<Self, CameraModelError> {
        let (x0, y0, side) = self.centre_square_crop();
        self.crop(x0, y0, side, side)?.resize(size, size)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ros_k(fx: f64, fy: f64, cx: f64, cy: f64) -> [f64; 9] {
        [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0]
    }

    fn cam(w: usize, h: usize, k: [f64; 9], model: &str, d: &[f64]) -> CameraModel {
        CameraModel::from_camera_info(w, h, model, d, &k).unwrap()
    }

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    #[test]
    fn principal_point_gets_the_half_pixel_shift() {
        let c = cam(
            640,
            480,
            ros_k(500.0, 510.0, 321.3, 238.7),
            "plumb_bob",
            &[0.1, -0.2, 0.0, 0.0, 0.05],
        );
        let p = c.project(&Vector3::new(0.0, 0.0, 2.0), 0.01);
        assert!(p.is_valid());
        assert!(
            close(p.x, 321.8, 1e-12) && close(p.y, 239.2, 1e-12),
            "{p:?}"
        );
        assert_eq!(c.opencv_k()[(0, 2)], 321.3);
        // An ideal 1920×1080 camera has its OpenCV principal point at (959.5, 539.5): in continuous
        // coordinates the image centre, and after the centre square exactly the 224² centre.
        let c = cam(1920, 1080, ros_k(900.0, 900.0, 959.5, 539.5), "", &[]);
        let p = c.project(&Vector3::new(0.0, 0.0, 1.0), 0.01);
        assert_eq!((p.x, p.y, p.u, p.v), (960.0, 540.0, 0.0, 0.0));
        let s = c.centre_square(224).unwrap();
        let p = s.project(&Vector3::new(0.0, 0.0, 1.0), 0.01);
        assert!(close(p.x, 112.0, 1e-12) && close(p.y, 112.0, 1e-12));
        assert!(close(p.u, 0.0, 1e-15) && close(p.v, 0.0, 1e-15));
    }

    #[test]
    fn pinhole_closed_form() {
        // x = fx·X/Z + cx + 0.5 = 400·0.3/1.5 + 99.5 + 0.5 = 80 + 100 = 180;
        // y = 420·(−0.6)/1.5 + 49.5 + 0.5 = −168 + 50 = −118 (outside the image, still valid).
        let c = cam(
            200,
            100,
            ros_k(400.0, 420.0, 99.5, 49.5),
            "plumb_bob",
            &[0.0; 5],
        );
        assert_eq!(*c.distortion(), Distortion::None);
        let p = c.project(&Vector3::new(0.3, -0.6, 1.5), 0.01);
        assert!(close(p.x, 180.0, 1e-12) && close(p.y, -118.0, 1e-12) && p.is_valid());
        assert!(
            close(p.u, 2.0 * 180.0 / 200.0 - 1.0, 1e-15)
                && close(p.v, -2.0 * 118.0 / 100.0 - 1.0, 1e-15)
        );
        assert_eq!(c.max_undistorted_radius(), f64::INFINITY);
        // Pinhole: 80° off axis is still inside the (absent) distortion domain.
        let t = 80f64.to_radians().tan();
        assert!(c.project(&Vector3::new(t, 0.0, 1.0), 0.01).is_valid());
    }

    #[test]
    fn plumb_bob_radial_only() {
        // k1 = −0.2, point (0.3, 0.4, 1): r² = 0.25, factor 1 − 0.2·0.25 = 0.95, so
        // (x'', y'') = (0.285, 0.38); x = 500·0.285 + 319.5 + 0.5 = 462.5,
        // y = 500·0.38 + 239.5 + 0.5 = 430.
        let c = cam(
            640,
            480,
            ros_k(500.0, 500.0, 319.5, 239.5),
            "plumb_bob",
            &[-0.2, 0.0, 0.0, 0.0],
        );
        for z in [1.0, 2.5] {
            let p = c.project(&Vector3::new(0.3 * z, 0.4 * z, z), 0.01);
            assert!(close(p.x, 462.5, 1e-9) && close(p.y, 430.0, 1e-9), "{p:?}");
            assert!(p.is_valid() && p.depth == z);
        }
    }

    #[test]
    fn plumb_bob_tangential_only() {
        // p1 = 0.01, point (0.1, 0.2, 1): r² = 0.05;
        // dx = 2·p1·x·y = 0.0004, dy = p1·(r² + 2y²) = 0.01·0.13 = 0.0013;
        // x = 100·0.1004 + 50 = 60.04, y = 100·0.2013 + 50 = 70.13.
        let c = cam(
            100,
            100,
            ros_k(100.0, 100.0, 49.5, 49.5),
            "plumb_bob",
            &[0.0, 0.0, 0.01, 0.0, 0.0],
        );
        let p = c.project(&Vector3::new(0.1, 0.2, 1.0), 0.01);
        assert!(close(p.x, 60.04, 1e-9) && close(p.y, 70.13, 1e-9), "{p:?}");
        // p2 = 0.01 mirrors it: dx = p2·(r² + 2x²) = 0.01·0.07 = 0.0007, dy = 2·p2·x·y = 0.0004.
        let c = cam(
            100,
            100,
            ros_k(100.0, 100.0, 49.5, 49.5),
            "plumb_bob",
            &[0.0, 0.0, 0.0, 0.01, 0.0],
        );
        let p = c.project(&Vector3::new(0.1, 0.2, 1.0), 0.01);
        assert!(close(p.x, 60.07, 1e-9) && close(p.y, 70.04, 1e-9), "{p:?}");
    }

    #[test]
    fn plumb_bob_all_terms() {
        // D = [k1 0.1, k2 −0.05, p1 0.001, p2 −0.002, k3 0.01], point (0.4, −0.2, 2) → (0.2, −0.1):
        // r² = 0.05, r⁴ = 0.0025, r⁶ = 0.000125;
        // radial = 1 + 0.005 − 0.000125 + 0.00000125 = 1.00487625;
        // dx = 2·0.001·0.2·(−0.1) + (−0.002)(0.05 + 0.08) = −0.00004 − 0.00026 = −0.0003;
        // dy = 0.001·(0.05 + 0.02) + 2·(−0.002)·0.2·(−0.1) = 0.00007 + 0.00008 = 0.00015;
        // x'' = 0.20097525 − 0.0003 = 0.20067525, y'' = −0.100487625 + 0.00015 = −0.100337625;
        // x = 600·x'' + 300 + 0.5 = 420.90515, y = 610·y'' + 200 + 0.5 = 139.29404875.
        let c = cam(
            640,
            400,
            ros_k(600.0, 610.0, 300.0, 200.0),
            "plumb_bob",
            &[0.1, -0.05, 0.001, -0.002, 0.01],
        );
        let p = c.project(&Vector3::new(0.4, -0.2, 2.0), 0.01);
        assert!(
            close(p.x, 420.90515, 1e-9) && close(p.y, 139.29404875, 1e-9),
            "{p:?}"
        );
    }

    #[test]
    fn rational_polynomial_closed_form() {
        // k1 = 0.2, k4 = 0.1, point (0.5, 0, 1): r² = 0.25, ratio = 1.05/1.025 = 42/41;
        // x = 400·0.5·42/41 + 199.5 + 0.5 = 8400/41 + 200, y = cy + 0.5 = 100.
        let c = cam(
            400,
            200,
            ros_k(400.0, 400.0, 199.5, 99.5),
            "rational_polynomial",
            &[0.2, 0.0, 0.0, 0.0, 0.0, 0.1, 0.0, 0.0],
        );
        let p = c.project(&Vector3::new(0.5, 0.0, 1.0), 0.01);
        assert!(
            close(p.x, 8400.0 / 41.0 + 200.0, 1e-9) && close(p.y, 100.0, 1e-12),
            "{p:?}"
        );
        // Every radial term plus tangential, at (0.6, 0.8) so r² = r⁴ = r⁶ = 1:
        // N = 1 + 0.1 + 0.01 + 0.001 = 1.111, Dn = 1 + 0.2 + 0.02 + 0.002 = 1.222;
        // dx = 2·p1·0.48 + p2·(1 + 0.72), dy = p1·(1 + 1.28) + 2·p2·0.48 with p1 = 0.003, p2 = 0.004:
        // dx = 0.00288 + 0.00688 = 0.00976, dy = 0.00684 + 0.00384 = 0.01068.
        let d = [0.1, 0.01, 0.003, 0.004, 0.001, 0.2, 0.02, 0.002];
        let c = cam(
            400,
            200,
            ros_k(400.0, 300.0, 199.5, 99.5),
            "rational_polynomial",
            &d,
        );
        let p = c.project(&Vector3::new(0.6, 0.8, 1.0), 0.01);
        let ratio = 1.111 / 1.222;
        let (xe, ye) = (0.6 * ratio + 0.00976, 0.8 * ratio + 0.01068);
        assert!(
            close(p.x, 400.0 * xe + 200.0, 1e-9) && close(p.y, 300.0 * ye + 100.0, 1e-9),
            "{p:?}"
        );
        assert!(p.is_valid());
    }

    #[test]
    fn equidistant_closed_form() {
        // k = 0: θ_d = θ. Point (1, 0, 1): r = 1, θ = π/4, x' = θ_d/r·1 = π/4;
        // x = 300·π/4 + 319.5 + 0.5, y = 240.
        let c = cam(
            640,
            480,
            ros_k(300.0, 300.0, 319.5, 239.5),
            "equidistant",
            &[0.0; 4],
        );
        assert_eq!(
            *c.distortion(),
            Distortion::Equidistant {
                k1: 0.0,
                k2: 0.0,
                k3: 0.0,
                k4: 0.0
            }
        );
        let p = c.project(&Vector3::new(1.0, 0.0, 1.0), 0.01);
        let q = std::f64::consts::FRAC_PI_4;
        assert!(
            close(p.x, 300.0 * q + 320.0, 1e-9) && close(p.y, 240.0, 1e-12),
            "{p:?}"
        );
        // k1 = −0.05, k2 = 0.01 at (0.6, 0.8, 1)·2: r = 1, θ = π/4,
        // θ_d = θ(1 − 0.05θ² + 0.01θ⁴); (x', y') = θ_d·(0.6, 0.8).
        let c = cam(
            640,
            480,
            ros_k(300.0, 310.0, 319.5, 239.5),
            "fisheye",
            &[-0.05, 0.01, 0.0, 0.0],
        );
        let p = c.project(&Vector3::new(1.2, 1.6, 2.0), 0.01);
        let th_d = q * (1.0 - 0.05 * q * q + 0.01 * q.powi(4));
        assert!(close(p.x, 300.0 * 0.6 * th_d + 320.0, 1e-9), "{p:?}");
        assert!(close(p.y, 310.0 * 0.8 * th_d + 240.0, 1e-9), "{p:?}");
        // On the optical axis (r = 0): the principal point, no 0/0.
        let p = c.project(&Vector3::new(0.0, 0.0, 3.0), 0.01);
        assert_eq!((p.x, p.y), (320.0, 240.0));
        // 85° off axis is fine for a fisheye that never folds, 90° (θ = π/2) is not.
        let t = 85f64.to_radians();
        assert!(c
            .project(&Vector3::new(t.sin(), 0.0, t.cos()), 0.01)
            .is_valid());
        let edge = c.project(&Vector3::new(1.0, 0.0, 0.0), -1.0);
        assert_eq!(edge.invalid, Some(Invalid::OutsideDistortionDomain));
    }

    #[test]
    fn plumb_bob_fold_is_invalid_not_wrapped() {
        // k1 = −0.5: r_d = r − 0.5r³, dr_d/dr = 1 − 1.5r² = 0 at r = √(2/3) ≈ 0.8165.
        let c = cam(
            640,
            480,
            ros_k(300.0, 300.0, 319.5, 239.5),
            "plumb_bob",
            &[-0.5, 0.0, 0.0, 0.0, 0.0],
        );
        assert!(close(
            c.max_undistorted_radius(),
            (2.0f64 / 3.0).sqrt(),
            1e-9
        ));
        assert!(c.project(&Vector3::new(0.8, 0.0, 1.0), 0.01).is_valid());
        // r = 1.2 would land at r_d = 1.2 − 0.5·1.728 = 0.336, well inside the image.
        let p = c.project(&Vector3::new(1.2, 0.0, 1.0), 0.01);
        assert!(close(p.x, 300.0 * 0.336 + 320.0, 1e-9));
        assert_eq!(p.invalid, Some(Invalid::OutsideDistortionDomain));
        assert_eq!(
            c.project(&Vector3::new(0.0, -0.85, 1.0), 0.01).invalid,
            Some(Invalid::OutsideDistortionDomain)
        );
        // k2 matters too: k1 = −0.5, k2 = 0.2: g(s) = 1 − 1.5s + 5·0.2·s² = 1 − 1.5s + s² > 0 for
        // all s (discriminant 2.25 − 4 < 0): never folds before the search bound.
        let c = cam(
            640,
            480,
            ros_k(300.0, 300.0, 319.5, 239.5),
            "plumb_bob",
            &[-0.5, 0.2, 0.0, 0.0],
        );
        assert!(close(c.max_undistorted_radius(), R_SEARCH_BOUND, 1e-9));
    }

    #[test]
    fn rational_and_fisheye_folds() {
        // Rational with k4 = −1: D = 1 − r² reaches 0 at r = 1, where r_d blows up.
        let c = cam(
            100,
            100,
            ros_k(50.0, 50.0, 49.5, 49.5),
            "rational_polynomial",
            &[0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0],
        );
        assert!(close(c.max_undistorted_radius(), 1.0, 1e-9));
        assert!(c.project(&Vector3::new(0.0, 0.99, 1.0), 0.01).is_valid());
        assert!(!c.project(&Vector3::new(0.0, 1.01, 1.0), 0.01).is_valid());
        // Rational k1 = −0.5 over k4 = 0.5: r_d = r(1 − s/2)/(1 + s/2); bracket
        // N·D + 2s(N'D − ND') = 1 − s²/4 − 2s = 0 at s = −4 + √20 = 0.47214, r = 0.68712.
        let c = cam(
            100,
            100,
            ros_k(50.0, 50.0, 49.5, 49.5),
            "rational_polynomial",
            &[-0.5, 0.0, 0.0, 0.0, 0.0, 0.5, 0.0, 0.0],
        );
        assert!(close(
            c.max_undistorted_radius(),
            (20f64.sqrt() - 4.0).sqrt(),
            1e-9
        ));
        // Fisheye k1 = −0.3: dθ_d/dθ = 1 − 0.9θ² = 0 at θ = 1/√0.9 ≈ 1.0541 rad (60.4°).
        let c = cam(
            100,
            100,
            ros_k(50.0, 50.0, 49.5, 49.5),
            "equidistant",
            &[-0.3, 0.0, 0.0, 0.0],
        );
        assert!(close(c.max_angle(), 1.0 / 0.9f64.sqrt(), 1e-9));
        let at = |deg: f64| {
            let t = deg.to_radians();
            c.project(&Vector3::new(0.0, t.sin(), t.cos()), 0.01)
        };
        assert!(at(58.0).is_valid());
        assert_eq!(at(62.0).invalid, Some(Invalid::OutsideDistortionDomain));
    }

    #[test]
    fn behind_and_too_close_are_invalid_with_finite_coordinates() {
        for (model, d) in [
            ("plumb_bob", &[0.1, 0.0, 0.0, 0.0][..]),
            ("equidistant", &[0.0; 4][..]),
            ("", &[][..]),
        ] {
            let c = cam(100, 100, ros_k(50.0, 50.0, 49.5, 49.5), model, d);
            for p in [
                Vector3::new(0.1, 0.1, -1.0),
                Vector3::new(0.1, 0.1, 0.0),
                Vector3::new(0.0, 0.0, 0.005),
                Vector3::new(0.0, 0.0, -2.0),
            ] {
                let q = c.project(&p, 0.01);
                assert_eq!(q.invalid, Some(Invalid::TooClose), "{model} {p:?}");
                assert!(q.x.is_finite() && q.y.is_finite() && q.u.is_finite() && q.v.is_finite());
            }
            assert!(c.project(&Vector3::new(0.1, 0.1, 0.02), 0.01).is_valid());
        }
    }

    /// Points spread over (and beyond) the field of view, all in front.
    fn sample_points() -> Vec<Vector3<f64>> {
        let mut v = Vec::new();
        for i in -3..=3 {
            for j in -2..=2 {
                v.push(Vector3::new(
                    0.21 * i as f64,
                    0.17 * j as f64 + 0.01,
                    1.0 + 0.1 * i as f64 * j as f64,
                ));
            }
        }
        v
    }

    #[test]
    fn crop_and_resize_fold_into_k() {
        let d = [-0.28, 0.09, 0.0012, -0.0007, -0.013];
        let base = cam(
            1920,
            1080,
            ros_k(1100.0, 1105.0, 951.2, 547.9),
            "plumb_bob",
            &d,
        );
        // Crop then resize, by hand on the continuous coordinate: x' = s·(x − x0).
        let cases = [
            (420usize, 0usize, 1080usize, 1080usize, 224usize, 224usize),
            (100, 50, 1600, 900, 800, 300),
            (0, 0, 1920, 1080, 640, 360),
        ];
        for (x0, y0, w, h, nw, nh) in cases {
            let folded = base.crop(x0, y0, w, h).unwrap().resize(nw, nh).unwrap();
            assert_eq!((folded.width(), folded.height()), (nw, nh));
            let (sx, sy) = (nw as f64 / w as f64, nh as f64 / h as f64);
            for p in sample_points() {
                let a = base.project(&p, 0.01);
                let b = folded.project(&p, 0.01);
                assert!(
                    close(b.x, sx * (a.x - x0 as f64), 1e-9)
                        && close(b.y, sy * (a.y - y0 as f64), 1e-9),
                    "{p:?}"
                );
                assert_eq!(a.invalid, b.invalid);
            }
        }
        // The 1920×1080 GoPro frame → 224² centre square is exactly that first case.
        let sq = base.centre_square(224).unwrap();
        assert_eq!(base.centre_square_crop(), (420, 0, 1080));
        let s = 224.0 / 1080.0;
        for p in sample_points() {
            let a = base.project(&p, 0.01);
            let b = sq.project(&p, 0.01);
            assert!(close(b.x, s * (a.x - 420.0), 1e-9) && close(b.y, s * a.y, 1e-9));
            assert!(close(b.u, 2.0 * s * (a.x - 420.0) / 224.0 - 1.0, 1e-12));
        }
        // K in both conventions: cx_cont' = s·(951.2 + 0.5 − 420), cx_ros' = s·(cx_ros − 420 + 0.5) − 0.5.
        assert!(close(sq.k()[(0, 2)], s * (951.7 - 420.0), 1e-12));
        assert!(close(
            sq.opencv_k()[(0, 2)],
            s * (951.2 - 420.0 + 0.5) - 0.5,
            1e-12
        ));
        assert!(
            close(sq.k()[(0, 0)], s * 1100.0, 1e-12) && close(sq.k()[(1, 1)], s * 1105.0, 1e-12)
        );
        // The distortion and its domain do not change.
        assert_eq!(sq.distortion(), base.distortion());
        assert_eq!(sq.max_angle(), base.max_angle());
        // Portrait images crop vertically: 1080×1920 → (0, 420).
        let portrait = cam(1080, 1920, ros_k(1100.0, 1100.0, 539.5, 959.5), "", &[]);
        assert_eq!(portrait.centre_square_crop(), (0, 420, 1080));
        let p = portrait
            .centre_square(224)
            .unwrap()
            .project(&Vector3::new(0.0, 0.0, 1.0), 0.01);
        assert!(close(p.x, 112.0, 1e-12) && close(p.y, 112.0, 1e-12));
    }

    #[test]
    fn bad_crops_and_resizes_are_refused() {
        let c = cam(640, 480, ros_k(500.0, 500.0, 319.5, 239.5), "", &[]);
        assert!(matches!(
            c.crop(600, 0, 100, 100),
            Err(CameraModelError::CropOutside { .. })
        ));
        assert!(matches!(
            c.crop(0, 0, 0, 10),
            Err(CameraModelError::CropOutside { .. })
        ));
        assert!(matches!(
            c.crop(usize::MAX, 0, 2, 10),
            Err(CameraModelError::CropOutside { .. })
        ));
        assert!(c.crop(40, 30, 600, 450).is_ok());
        assert!(matches!(
            c.resize(0, 10),
            Err(CameraModelError::EmptyImage { .. })
        ));
        assert!(c.centre_square(0).is_err());
    }

    #[test]
    fn from_camera_info_parses_ros_conventions() {
        let p = |m: &str, d: &[f64]| Distortion::from_ros(m, d);
        // D = [k1, k2, p1, p2, k3 (, k4, k5, k6)], a missing k3 (.. k6) is 0.
        let plumb_bob = |k3| Distortion::PlumbBob {
            k1: 0.1,
            k2: 0.2,
            p1: 0.3,
            p2: 0.4,
            k3,
        };
        assert_eq!(
            p("plumb_bob", &[0.1, 0.2, 0.3, 0.4, 0.5]).unwrap(),
            plumb_bob(0.5)
        );
        assert_eq!(
            p("plumb_bob", &[0.1, 0.2, 0.3, 0.4]).unwrap(),
            plumb_bob(0.0)
        );
        assert_eq!(p("plumb_bob", &[]).unwrap(), Distortion::None);
        assert_eq!(p("plumb_bob", &[0.0; 5]).unwrap(), Distortion::None);
        assert_eq!(p("", &[]).unwrap(), Distortion::None);
        let full = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0];
        let rational = |k4, k5, k6| Distortion::RationalPolynomial {
            k1: 1.0,
            k2: 2.0,
            p1: 3.0,
            p2: 4.0,
            k3: 5.0,
            k4,
            k5,
            k6,
        };
        assert_eq!(
            p("rational_polynomial", &full).unwrap(),
            rational(6.0, 7.0, 8.0)
        );
        assert_eq!(
            p("rational_polynomial", &full[..5]).unwrap(),
            rational(0.0, 0.0, 0.0)
        );
        assert_eq!(
            p("rational_polynomial", &[0.0; 8]).unwrap(),
            Distortion::None
        );
        let fish = Distortion::Equidistant {
            k1: 1.0,
            k2: 2.0,
            k3: 3.0,
            k4: 4.0,
        };
        assert_eq!(p("equidistant", &full[..4]).unwrap(), fish);
        assert_eq!(p("fisheye", &full[..4]).unwrap(), fish);
        // Empty D is no distortion for any model, but an all-zero fisheye D is still a fisheye.
        assert_eq!(p("equidistant", &[]).unwrap(), Distortion::None);
        assert!(matches!(
            p("equidistant", &[0.0; 4]).unwrap(),
            Distortion::Equidistant { .. }
        ));

        let count = |m: &str, d: &[f64]| match p(m, d) {
            Err(CameraModelError::WrongCoefficientCount { model, got, .. }) => (model, got),
            other => panic!("{m} {d:?}: {other:?}"),
        };
        assert_eq!(
            count("plumb_bob", &[0.1, 0.2, 0.3]),
            ("plumb_bob".into(), 3)
        );
        assert_eq!(count("plumb_bob", &full), ("plumb_bob".into(), 8));
        assert_eq!(
            count("rational_polynomial", &full[..6]),
            ("rational_polynomial".into(), 6)
        );
        assert_eq!(count("equidistant", &full[..5]), ("equidistant".into(), 5));
        let e = p("kannala_brandt", &[0.1]).unwrap_err();
        assert_eq!(e, CameraModelError::UnknownModel("kannala_brandt".into()));
        assert!(e.to_string().contains("'kannala_brandt'"));
        assert!(matches!(p("", &[0.1]), Err(CameraModelError::UnknownModel(m)) if m.is_empty()));
        assert!(matches!(
            p("plumb_bob", &[0.1, f64::NAN, 0.0, 0.0]),
            Err(CameraModelError::NonFiniteCoefficient { index: 1, .. })
        ));

        // K: row-major, OpenCV convention, validated.
        let c = CameraModel::from_camera_info(
            640,
            480,
            "plumb_bob",
            &[0.1, 0.0, 0.0, 0.0, 0.0],
            &ros_k(500.0, 510.0, 320.0, 240.0),
        )
        .unwrap();
        assert_eq!(
            (c.k()[(0, 0)], c.k()[(1, 1)], c.k()[(0, 2)], c.k()[(1, 2)]),
            (500.0, 510.0, 320.5, 240.5)
        );
        assert_eq!((c.width(), c.height()), (640, 480));
        let bad = |k: [f64; 9], w: usize| CameraModel::from_camera_info(w, 480, "", &[], &k);
        assert!(
            matches!(bad([0.0; 9], 640), Err(CameraModelError::BadIntrinsics { reason, .. }) if reason.contains("uncalibrated"))
        );
        assert!(matches!(
            bad(ros_k(-500.0, 500.0, 320.0, 240.0), 640),
            Err(CameraModelError::BadIntrinsics { .. })
        ));
        assert!(
            matches!(bad([500.0, 1.0, 320.0, 0.0, 500.0, 240.0, 0.0, 0.0, 1.0], 640), Err(CameraModelError::BadIntrinsics { reason, .. }) if reason.contains("skew"))
        );
        assert!(matches!(
            bad([500.0, 0.0, 320.0, 0.0, 500.0, 240.0, 0.0, 0.0, 2.0], 640),
            Err(CameraModelError::BadIntrinsics { .. })
        ));
        assert!(matches!(
            bad(
                [500.0, 0.0, f64::NAN, 0.0, 500.0, 240.0, 0.0, 0.0, 1.0],
                640
            ),
            Err(CameraModelError::BadIntrinsics { .. })
        ));
        assert!(matches!(
            bad(ros_k(500.0, 500.0, 320.0, 240.0), 0),
            Err(CameraModelError::EmptyImage { .. })
        ));
        assert!(matches!(
            CameraModel::from_camera_info(
                640,
                480,
                "pinhole_deluxe",
                &[],
                &ros_k(500.0, 500.0, 320.0, 240.0)
            ),
            Err(CameraModelError::UnknownModel(_))
        ));
    }
}
