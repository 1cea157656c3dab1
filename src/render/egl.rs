//! An offscreen OpenGL context from EGL, made the way dm_control's `MUJOCO_GL=egl` makes one: the EGL
//! devices are enumerated (`EGL_EXT_device_enumeration`), the first one whose platform display initialises
//! is used (or `MUJOCO_EGL_DEVICE_ID`), a config with 8-bit RGBA, a 24-bit depth and an 8-bit stencil buffer
//! renderable by desktop OpenGL is chosen, and a context is made current with no surface (MuJoCo draws into
//! its own offscreen framebuffer).
//!
//! libEGL is opened at run time with `RTLD_GLOBAL`, so the binary runs (and trains) on machines without it,
//! and MuJoCo's GL loader finds `eglGetProcAddress` among the process's global symbols. On a machine with
//! only a CPU, Mesa's software device (llvmpipe) is the device; on a GPU machine, the GPU driver's.

use std::ffi::{CStr, CString, c_char, c_void};
use std::marker::PhantomData;

use super::RenderError;

type EglInt = i32;
type EglEnum = u32;
type EglBoolean = u32;
type Ptr = *mut c_void;

const EGL_NONE: EglInt = 0x3038;
const EGL_SUCCESS: EglInt = 0x3000;
const EGL_PLATFORM_DEVICE_EXT: EglEnum = 0x313F;
const EGL_SURFACE_TYPE: EglInt = 0x3033;
const EGL_PBUFFER_BIT: EglInt = 0x0001;
const EGL_RED_SIZE: EglInt = 0x3024;
const EGL_GREEN_SIZE: EglInt = 0x3023;
const EGL_BLUE_SIZE: EglInt = 0x3022;
const EGL_ALPHA_SIZE: EglInt = 0x3021;
const EGL_DEPTH_SIZE: EglInt = 0x3025;
const EGL_STENCIL_SIZE: EglInt = 0x3026;
const EGL_COLOR_BUFFER_TYPE: EglInt = 0x303F;
const EGL_RGB_BUFFER: EglInt = 0x308E;
const EGL_RENDERABLE_TYPE: EglInt = 0x3040;
const EGL_OPENGL_BIT: EglInt = 0x0008;
const EGL_OPENGL_API: EglEnum = 0x30A2;
const GL_VENDOR: u32 = 0x1F00;
const GL_RENDERER: u32 = 0x1F01;

/// The library name tried, and what to install when it is missing.
const LIBRARY: &str = "libEGL.so.1";
pub(crate) const INSTALL_HINT: &str = "install EGL and Mesa's drivers (Debian: apt-get install libegl1 \
     libegl-mesa0 libgl1-mesa-dri), or point FBM_EGL_LIBRARY at a libEGL";

/// The EGL entry points used, resolved once from the opened library.
struct Api {
    get_error: unsafe extern "C" fn() -> EglInt,
    get_proc_address: unsafe extern "C" fn(*const c_char) -> Ptr,
    initialize: unsafe extern "C" fn(Ptr, *mut EglInt, *mut EglInt) -> EglBoolean,
    terminate: unsafe extern "C" fn(Ptr) -> EglBoolean,
    choose_config:
        unsafe extern "C" fn(Ptr, *const EglInt, *mut Ptr, EglInt, *mut EglInt) -> EglBoolean,
    bind_api: unsafe extern "C" fn(EglEnum) -> EglBoolean,
    create_context: unsafe extern "C" fn(Ptr, Ptr, Ptr, *const EglInt) -> Ptr,
    destroy_context: unsafe extern "C" fn(Ptr, Ptr) -> EglBoolean,
    make_current: unsafe extern "C" fn(Ptr, Ptr, Ptr, Ptr) -> EglBoolean,
}

/// Opens libEGL (`FBM_EGL_LIBRARY` or `libEGL.so.1`) into the global symbol namespace.
fn open() -> Result<(*mut c_void, String), RenderError> {
    let name = std::env::var("FBM_EGL_LIBRARY").unwrap_or_else(|_| LIBRARY.to_string());
    let c = CString::new(name.clone())
        .map_err(|_| RenderError::Egl(format!("FBM_EGL_LIBRARY={name:?} holds a NUL byte")))?;
    // SAFETY: dlopen with a valid NUL-terminated name; the handle is never closed (MuJoCo keeps using it).
    let handle = unsafe { libc::dlopen(c.as_ptr(), libc::RTLD_NOW | libc::RTLD_GLOBAL) };
    if handle.is_null() {
        return Err(RenderError::Egl(format!(
            "cannot load {name} (offscreen rendering needs EGL): {INSTALL_HINT}"
        )));
    }
    Ok((handle, name))
}

fn symbol(handle: *mut c_void, library: &str, name: &str) -> Result<Ptr, RenderError> {
    let c = CString::new(name).expect("symbol names hold no NUL");
    // SAFETY: a valid handle from dlopen and a NUL-terminated symbol name.
    let p = unsafe { libc::dlsym(handle, c.as_ptr()) };
    if p.is_null() {
        return Err(RenderError::Egl(format!(
            "{library} has no {name}: it is not an EGL library; {INSTALL_HINT}"
        )));
    }
    Ok(p)
}

impl Api {
    fn load() -> Result<Api, RenderError> {
        let (h, lib) = open()?;
        // SAFETY: each symbol is transmuted to the signature the EGL 1.5 specification gives it.
        unsafe {
            Ok(Api {
                get_error: std::mem::transmute::<Ptr, _>(symbol(h, &lib, "eglGetError")?),
                get_proc_address: std::mem::transmute::<Ptr, _>(symbol(
                    h,
                    &lib,
                    "eglGetProcAddress",
                )?),
                initialize: std::mem::transmute::<Ptr, _>(symbol(h, &lib, "eglInitialize")?),
                terminate: std::mem::transmute::<Ptr, _>(symbol(h, &lib, "eglTerminate")?),
                choose_config: std::mem::transmute::<Ptr, _>(symbol(h, &lib, "eglChooseConfig")?),
                bind_api: std::mem::transmute::<Ptr, _>(symbol(h, &lib, "eglBindAPI")?),
                create_context: std::mem::transmute::<Ptr, _>(symbol(h, &lib, "eglCreateContext")?),
                destroy_context: std::mem::transmute::<Ptr, _>(symbol(
                    h,
                    &lib,
                    "eglDestroyContext",
                )?),
                make_current: std::mem::transmute::<Ptr, _>(symbol(h, &lib, "eglMakeCurrent")?),
            })
        }
    }

    /// An extension or core function by name, through `eglGetProcAddress`.
    fn proc(&self, name: &str) -> Option<Ptr> {
        let c = CString::new(name).ok()?;
        // SAFETY: eglGetProcAddress takes any NUL-terminated name and returns null for unknown ones.
        let p = unsafe { (self.get_proc_address)(c.as_ptr()) };
        (!p.is_null()).then_some(p)
    }

    fn error(&self, what: &str) -> RenderError {
        // SAFETY: eglGetError has no preconditions.
        let code = unsafe { (self.get_error)() };
        RenderError::Egl(format!("{what} failed (EGL error 0x{code:04X})"))
    }
}

/// A current offscreen OpenGL context; it stays current on the thread that made it, so it is neither `Send`
/// nor `Sync`.
pub(crate) struct GlContext {
    api: Api,
    display: Ptr,
    context: Ptr,
    /// `GL_VENDOR` and `GL_RENDERER` of the context, e.g. "Mesa" and "llvmpipe (LLVM 15.0.6, 256 bits)".
    pub(crate) renderer: String,
    _not_send: PhantomData<*const ()>,
}

impl GlContext {
    pub(crate) fn new() -> Result<GlContext, RenderError> {
        let api = Api::load()?;
        type QueryDevices = unsafe extern "C" fn(EglInt, *mut Ptr, *mut EglInt) -> EglBoolean;
        type PlatformDisplay = unsafe extern "C" fn(EglEnum, Ptr, *const EglInt) -> Ptr;
        let (Some(qd), Some(pd)) = (
            api.proc("eglQueryDevicesEXT"),
            api.proc("eglGetPlatformDisplayEXT"),
        ) else {
            return Err(RenderError::Egl(format!(
                "this EGL has no device enumeration (EGL_EXT_device_enumeration, EGL_EXT_platform_device); \
                 {INSTALL_HINT}"
            )));
        };
        // SAFETY: both pointers were returned by eglGetProcAddress for these names.
        let (query_devices, platform_display) = unsafe {
            (
                std::mem::transmute::<Ptr, QueryDevices>(qd),
                std::mem::transmute::<Ptr, PlatformDisplay>(pd),
            )
        };
        let mut devices = [std::ptr::null_mut(); 16];
        let mut n = 0;
        // SAFETY: the array holds 16 entries, as passed.
        if unsafe { query_devices(16, devices.as_mut_ptr(), &mut n) } == 0 || n <= 0 {
            return Err(RenderError::Egl(format!(
                "EGL lists no devices; {INSTALL_HINT}"
            )));
        }
        let devices = &devices[..n as usize];
        let chosen: Vec<usize> = match std::env::var("MUJOCO_EGL_DEVICE_ID") {
            Ok(v) => {
                let i: usize = v.trim().parse().map_err(|_| {
                    RenderError::Egl(format!("MUJOCO_EGL_DEVICE_ID={v:?} is not a device index"))
                })?;
                if i >= devices.len() {
                    return Err(RenderError::Egl(format!(
                        "MUJOCO_EGL_DEVICE_ID={i}, but EGL lists {} devices",
                        devices.len()
                    )));
                }
                vec![i]
            }
            Err(_) => (0..devices.len()).collect(),
        };
        let mut display = std::ptr::null_mut();
        for &i in &chosen {
            // SAFETY: a device handle from eglQueryDevicesEXT and no attributes.
            let d =
                unsafe { platform_display(EGL_PLATFORM_DEVICE_EXT, devices[i], std::ptr::null()) };
            let (mut major, mut minor) = (0, 0);
            // SAFETY: d is a display handle (possibly EGL_NO_DISPLAY, which eglInitialize rejects).
            if !d.is_null() && unsafe { (api.initialize)(d, &mut major, &mut minor) } != 0 {
                display = d;
                break;
            }
        }
        if display.is_null() {
            return Err(api.error(&format!(
                "initialising an EGL display on any of {} devices ({INSTALL_HINT})",
                devices.len()
            )));
        }
        let attributes = [
            EGL_RED_SIZE,
            8,
            EGL_GREEN_SIZE,
            8,
            EGL_BLUE_SIZE,
            8,
            EGL_ALPHA_SIZE,
            8,
            EGL_DEPTH_SIZE,
            24,
            EGL_STENCIL_SIZE,
            8,
            EGL_COLOR_BUFFER_TYPE,
            EGL_RGB_BUFFER,
            EGL_SURFACE_TYPE,
            EGL_PBUFFER_BIT,
            EGL_RENDERABLE_TYPE,
            EGL_OPENGL_BIT,
            EGL_NONE,
        ];
        let mut config = std::ptr::null_mut();
        let mut found = 0;
        // SAFETY: a NONE-terminated attribute list and room for one config.
        let ok = unsafe {
            (api.choose_config)(display, attributes.as_ptr(), &mut config, 1, &mut found)
        };
        let fail = |api: &Api, what: &str| {
            let e = api.error(what);
            // SAFETY: the display was initialised above.
            unsafe { (api.terminate)(display) };
            e
        };
        if ok == 0 || found < 1 {
            return Err(fail(
                &api,
                "choosing an RGBA8 / depth 24 / stencil 8 OpenGL config",
            ));
        }
        // SAFETY: a valid enum.
        if unsafe { (api.bind_api)(EGL_OPENGL_API) } == 0 {
            return Err(fail(&api, "binding the OpenGL API"));
        }
        // SAFETY: display and config are valid; no share context and no attributes.
        let context = unsafe {
            (api.create_context)(display, config, std::ptr::null_mut(), std::ptr::null())
        };
        if context.is_null() {
            return Err(fail(&api, "creating an OpenGL context"));
        }
        // SAFETY: a surfaceless make-current (EGL_KHR_surfaceless_context) of the new context.
        if unsafe {
            (api.make_current)(display, std::ptr::null_mut(), std::ptr::null_mut(), context)
        } == 0
        {
            // SAFETY: the context was made on this display.
            unsafe { (api.destroy_context)(display, context) };
            return Err(fail(&api, "making the OpenGL context current"));
        }
        let mut ctx = GlContext {
            api,
            display,
            context,
            renderer: String::new(),
            _not_send: PhantomData,
        };
        ctx.renderer = format!(
            "{} {}",
            ctx.gl_string(GL_VENDOR),
            ctx.gl_string(GL_RENDERER)
        );
        // SAFETY: eglGetError has no preconditions; clears any error left by the queries above.
        let _ = unsafe { (ctx.api.get_error)() } == EGL_SUCCESS;
        Ok(ctx)
    }

    /// `glGetString(name)` of the current context, or "?" where the driver does not give it.
    fn gl_string(&self, name: u32) -> String {
        type GetString = unsafe extern "C" fn(u32) -> *const c_char;
        let Some(p) = self.api.proc("glGetString") else {
            return "?".into();
        };
        // SAFETY: glGetString has this signature; the context is current on this thread.
        let s = unsafe { std::mem::transmute::<Ptr, GetString>(p)(name) };
        if s.is_null() {
            return "?".into();
        }
        // SAFETY: GL returns a static NUL-terminated string.
        unsafe { CStr::from_ptr(s) }.to_string_lossy().into_owned()
    }
}

impl Drop for GlContext {
    fn drop(&mut self) {
        // SAFETY: the context and display were made by `new`; release the context, then the display.
        unsafe {
            (self.api.make_current)(
                self.display,
                std::ptr::null_mut(),
                std::ptr::null_mut(),
                std::ptr::null_mut(),
            );
            (self.api.destroy_context)(self.display, self.context);
            (self.api.terminate)(self.display);
        }
    }
}
