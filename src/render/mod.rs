//! Pictures of the simulations, drawn by MuJoCo's own renderer (`mjv_updateScene`, `mjr_render`,
//! `mjr_readPixels`) in an offscreen EGL context, with the call sequence of dm_control's `physics.render`:
//! a scene of at least 1000 geoms, a context at font scale 150 (smaller under 360 pixels tall: [`font_scale`]),
//! MuJoCo's default visual options and
//! perturbation, the offscreen framebuffer, and the picture flipped to top-down rows. Camera -1 is MuJoCo's
//! default free camera, as in dm_control; the others are the model's fixed cameras, by index or name.
//!
//! Only this folder touches MuJoCo's rendering FFI; simulation stays in `env::physics`.

mod egl;
pub mod output;
pub mod record;

pub use record::{RecordSpec, Recorder};

use std::ffi::CString;

use mujoco_rs::mujoco_c as ffi;
use mujoco_rs::prelude::MjtObjBase;

use crate::env::physics::Physics;
use crate::env::{Domain, Simulator};

/// dm_control's scene size: at least 1000 geoms, more where its estimate of the model's renderable geoms
/// (`_estimate_max_renderable_geoms`) is larger.
fn max_geom(m: &ffi::mjModel) -> i32 {
    let frames = [m.nbody, m.ngeom, m.nsite, m.ncam, m.nlight]
        .into_iter()
        .max()
        .unwrap_or(0);
    let estimate = 3 * frames
        + 4 * m.ngeom
        + 3 * m.nbody
        + m.nsite
        + m.ntendon
        + m.njnt
        + m.nu
        + m.nskin
        + m.ncam
        + m.nlight;
    estimate.max(1000) as i32
}

#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error("{0}")]
    Egl(String),
    #[error("{0}")]
    Camera(String),
    #[error("{0}")]
    Size(String),
    #[error("{0}")]
    Write(String),
    #[error(transparent)]
    Env(#[from] crate::env::EnvError),
}

/// Which camera a picture is taken from.
#[derive(Clone, Debug, PartialEq)]
pub enum Camera {
    /// MuJoCo's default free camera (dm_control's `camera_id=-1`).
    Free,
    /// A camera of the model, by index.
    Index(usize),
    /// A camera of the model, by name (`side`, `back`; quadruped `global`, `x`, `y`, `egocentric`).
    Name(String),
}

impl std::str::FromStr for Camera {
    type Err = String;
    fn from_str(s: &str) -> Result<Camera, String> {
        let s = s.trim();
        if s == "-1" || s == "free" {
            return Ok(Camera::Free);
        }
        if s.is_empty() {
            return Err("a camera is an index (-1 for the free camera) or a name".into());
        }
        Ok(match s.parse::<usize>() {
            Ok(i) => Camera::Index(i),
            Err(_) => Camera::Name(s.to_string()),
        })
    }
}

impl Camera {
    /// The camera the usual pixel benchmarks take of `domain` (DrQ, Dreamer): walker and cheetah `side`
    /// (index 0), quadruped `y` (index 2).
    pub fn default_for(domain: Domain) -> Camera {
        match domain {
            Domain::Walker | Domain::Cheetah => Camera::Name("side".into()),
            Domain::Quadruped => Camera::Name("y".into()),
        }
    }
}

/// What is written over a frame: lines at the top left, and whether the frame is marked (a red border and a
/// label at the bottom right), e.g. where the agent's observation was dropped.
#[derive(Clone, Debug, Default)]
pub struct Overlay {
    pub lines: Vec<String>,
    pub mark: Option<String>,
}

impl Overlay {
    /// The overlay of a `width` × `height` picture: the title, the task line and the step line from 240
    /// pixels tall up; below, where the smallest font still takes about 17 pixels a line, two lines (the
    /// title, or the task line without one, then the step line), each cut to the picture's width, so that
    /// the text keeps to the top third of the frame.
    pub fn fitted(
        width: usize,
        height: usize,
        title: &str,
        task_line: String,
        step_line: String,
        mark: Option<String>,
    ) -> Overlay {
        let compact = height < 240;
        let lines = if !compact {
            let mut l = Vec::new();
            if !title.is_empty() {
                l.push(title.to_string());
            }
            l.extend([task_line, step_line]);
            l
        } else {
            // about 7 pixels a character at the smallest font
            let fit = |s: String| s.chars().take((width / 7).max(4)).collect::<String>();
            let first = if title.is_empty() {
                task_line
            } else {
                title.to_string()
            };
            vec![fit(first), fit(step_line)]
        };
        let mark = mark.map(|m| if compact { "dropped".to_string() } else { m });
        Overlay { lines, mark }
    }
}

/// One RGB picture, rows top to bottom, 3 bytes per pixel.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    pub width: usize,
    pub height: usize,
    pub rgb: Vec<u8>,
}

impl Frame {
    /// Frames side by side (all of one height), left to right.
    pub fn side_by_side(frames: &[&Frame]) -> Frame {
        let height = frames.first().map_or(0, |f| f.height);
        assert!(
            frames.iter().all(|f| f.height == height),
            "frames of different heights"
        );
        let width: usize = frames.iter().map(|f| f.width).sum();
        let mut rgb = Vec::with_capacity(width * height * 3);
        for y in 0..height {
            for f in frames {
                rgb.extend_from_slice(&f.rgb[y * f.width * 3..(y + 1) * f.width * 3]);
            }
        }
        Frame { width, height, rgb }
    }
}

/// A renderer for one domain's models: an offscreen GL context, MuJoCo's GPU-side copy of the model
/// (meshes, textures, height fields), a scene and a camera. It renders any physics of that domain (the
/// environments of a rollout), on the thread that made it.
pub struct Renderer {
    scene: Box<ffi::mjvScene>,
    context: Box<ffi::mjrContext>,
    option: Box<ffi::mjvOption>,
    perturb: Box<ffi::mjvPerturb>,
    camera: ffi::mjvCamera,
    width: usize,
    height: usize,
    domain: Domain,
    // dropped last: the GL objects above are freed while it is current
    gl: egl::GlContext,
}

/// A zeroed MuJoCo struct on the heap, for its `*_default*` function to fill.
fn boxed_zeroed<T>() -> Box<T> {
    // SAFETY: the MuJoCo structs used here are plain C data (numbers and pointers), for which all-zero
    // bytes are a valid value; each is then initialised by its MuJoCo default function.
    unsafe { Box::new(std::mem::zeroed()) }
}

/// The overlay's font scale for a picture `height` pixels tall: dm_control's 150 from 360 pixels up (the
/// default 480×360), 100 from 240, 50 below, so that the overlay's three lines keep to the top of a small
/// picture (the scale changes only the text, not the scene's pixels).
pub fn font_scale(height: usize) -> i32 {
    let scale = match height {
        360.. => ffi::mjtFontScale_::mjFONTSCALE_150,
        240..360 => ffi::mjtFontScale_::mjFONTSCALE_100,
        _ => ffi::mjtFontScale_::mjFONTSCALE_50,
    };
    scale as i32
}

/// The smallest picture an overlay is drawn on: below it the text at the smallest font scale would cover
/// most of the frame.
pub const OVERLAY_MIN: (usize, usize) = (128, 96);

impl Renderer {
    /// A renderer of `width × height` pictures of `sim`'s domain from `camera`.
    pub fn new(
        sim: &Simulator,
        width: usize,
        height: usize,
        camera: &Camera,
    ) -> Result<Renderer, RenderError> {
        if width == 0 || height == 0 || width > 4096 || height > 4096 {
            return Err(RenderError::Size(format!(
                "a picture of {width}x{height} pixels: each side must be 1 to 4096"
            )));
        }
        let physics = sim.physics();
        let cam = camera_of(physics, camera)?;
        let gl = egl::GlContext::new()?;
        let m = physics.model_ptr();
        let mut scene = boxed_zeroed::<ffi::mjvScene>();
        let mut context = boxed_zeroed::<ffi::mjrContext>();
        let mut option = boxed_zeroed::<ffi::mjvOption>();
        let mut perturb = boxed_zeroed::<ffi::mjvPerturb>();
        // SAFETY: valid model; the structs are heap-allocated and initialised by MuJoCo's own functions; the
        // GL context is current on this thread for mjr_makeContext.
        unsafe {
            ffi::mjv_defaultOption(option.as_mut());
            ffi::mjv_defaultPerturb(perturb.as_mut());
            ffi::mjv_defaultScene(scene.as_mut());
            ffi::mjv_makeScene(m, scene.as_mut(), max_geom(&*m));
            ffi::mjr_defaultContext(context.as_mut());
            ffi::mjr_makeContext(m, context.as_mut(), font_scale(height));
            let (w, h) = (context.offWidth as usize, context.offHeight as usize);
            if width > w || height > h {
                // a larger picture than the model's <global offwidth offheight>: grow the offscreen buffer
                ffi::mjr_resizeOffscreen(width as i32, height as i32, context.as_mut());
            }
        }
        if context.offFBO == 0 {
            return Err(RenderError::Egl(format!(
                "MuJoCo could not make its offscreen framebuffer on {}",
                gl.renderer
            )));
        }
        Ok(Renderer {
            scene,
            context,
            option,
            perturb,
            camera: cam,
            width,
            height,
            domain: sim.domain(),
            gl,
        })
    }

    /// The GL implementation drawing the pictures, e.g. "Mesa llvmpipe (LLVM 15.0.6, 256 bits)".
    pub fn gl_renderer(&self) -> &str {
        &self.gl.renderer
    }

    pub fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    /// A picture of `sim`'s current state (its positions must be computed: any state after a reset, a step
    /// or `set_state`), with `overlay` drawn over it.
    pub fn render(&mut self, sim: &Simulator, overlay: Option<&Overlay>) -> Frame {
        assert_eq!(
            sim.domain(),
            self.domain,
            "a renderer draws the domain it was made for"
        );
        let physics = sim.physics();
        let viewport = ffi::mjrRect {
            left: 0,
            bottom: 0,
            width: self.width as i32,
            height: self.height as i32,
        };
        let mut rgb = vec![0u8; self.width * self.height * 3];
        let texts = overlay.map(|o| {
            let c = |s: &str| CString::new(s.replace('\0', " ")).expect("NULs were replaced");
            (c(&o.lines.join("\n")), o.mark.as_deref().map(c))
        });
        // SAFETY: valid model and data of the renderer's domain (mjv_updateScene only reads the data); the
        // scene and context were made for a model of this domain and the GL context is current on this
        // thread; `rgb` holds width × height × 3 bytes.
        unsafe {
            ffi::mjv_updateScene(
                physics.model_ptr(),
                physics.data_ptr(),
                self.option.as_ref(),
                self.perturb.as_ref(),
                &mut self.camera,
                ffi::mjtCatBit_::mjCAT_ALL as i32,
                self.scene.as_mut(),
            );
            ffi::mjr_setBuffer(
                ffi::mjtFramebuffer_::mjFB_OFFSCREEN as i32,
                self.context.as_mut(),
            );
            ffi::mjr_render(viewport, self.scene.as_mut(), self.context.as_ref());
            if let Some((lines, mark)) = &texts {
                ffi::mjr_overlay(
                    ffi::mjtFont_::mjFONT_NORMAL as i32,
                    ffi::mjtGridPos_::mjGRID_TOPLEFT as i32,
                    viewport,
                    lines.as_ptr(),
                    std::ptr::null(),
                    self.context.as_ref(),
                );
                if let Some(mark) = mark {
                    let b = (self.width.min(self.height) / 60).max(2) as i32;
                    let (w, h) = (self.width as i32, self.height as i32);
                    for r in [
                        ffi::mjrRect {
                            left: 0,
                            bottom: 0,
                            width: w,
                            height: b,
                        },
                        ffi::mjrRect {
                            left: 0,
                            bottom: h - b,
                            width: w,
                            height: b,
                        },
                        ffi::mjrRect {
                            left: 0,
                            bottom: 0,
                            width: b,
                            height: h,
                        },
                        ffi::mjrRect {
                            left: w - b,
                            bottom: 0,
                            width: b,
                            height: h,
                        },
                    ] {
                        ffi::mjr_rectangle(r, 0.9, 0.1, 0.1, 1.0);
                    }
                    ffi::mjr_overlay(
                        ffi::mjtFont_::mjFONT_NORMAL as i32,
                        ffi::mjtGridPos_::mjGRID_BOTTOMRIGHT as i32,
                        viewport,
                        mark.as_ptr(),
                        std::ptr::null(),
                        self.context.as_ref(),
                    );
                }
            }
            ffi::mjr_readPixels(
                rgb.as_mut_ptr(),
                std::ptr::null_mut(),
                viewport,
                self.context.as_ref(),
            );
        }
        // OpenGL's rows run bottom to top
        let row = self.width * 3;
        let mut flipped = vec![0u8; rgb.len()];
        for (y, dst) in flipped.chunks_exact_mut(row).enumerate() {
            let src = self.height - 1 - y;
            dst.copy_from_slice(&rgb[src * row..(src + 1) * row]);
        }
        Frame {
            width: self.width,
            height: self.height,
            rgb: flipped,
        }
    }
}

impl Drop for Renderer {
    fn drop(&mut self) {
        // SAFETY: made by mjv_makeScene and mjr_makeContext; the GL context (dropped after this) is current.
        unsafe {
            ffi::mjr_freeContext(self.context.as_mut());
            ffi::mjv_freeScene(self.scene.as_mut());
        }
    }
}

/// The MuJoCo camera for `camera` on `physics`' model, as dm_control's `Camera` sets it up.
fn camera_of(physics: &Physics, camera: &Camera) -> Result<ffi::mjvCamera, RenderError> {
    let ncam = physics.ncam();
    let names = || {
        (0..ncam)
            .map(|i| format!("{i} = {}", physics.name_of(MjtObjBase::mjOBJ_CAMERA, i)))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let fixed = match camera {
        Camera::Free => None,
        Camera::Index(i) if *i < ncam => Some(*i),
        Camera::Index(i) => {
            return Err(RenderError::Camera(format!(
                "camera {i}: the model has {ncam} cameras ({}), or -1 for the free camera",
                names()
            )));
        }
        Camera::Name(n) => Some(physics.id(MjtObjBase::mjOBJ_CAMERA, n).map_err(|_| {
            RenderError::Camera(format!(
                "the model has no camera named '{n}' (its cameras: {}; or -1 for the free camera)",
                names()
            ))
        })?),
    };
    let mut cam: ffi::mjvCamera = *boxed_zeroed();
    // SAFETY: a valid model and a camera struct to fill.
    unsafe {
        match fixed {
            None => ffi::mjv_defaultFreeCamera(physics.model_ptr(), &mut cam),
            Some(i) => {
                ffi::mjv_defaultCamera(&mut cam);
                cam.type_ = ffi::mjtCamera_::mjCAMERA_FIXED as i32;
                cam.fixedcamid = i as i32;
            }
        }
    }
    Ok(cam)
}
