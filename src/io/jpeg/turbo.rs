//! The few TurboJPEG calls decoding needs, declared against the static library `mozjpeg-sys`
//! builds (its `turbojpeg_api` feature compiles `turbojpeg.c`; the crate's own bindings cover
//! only the libjpeg interface, whose errors unwind through C).

use std::ffi::{c_char, c_int, c_ulong, c_void, CStr};

// Linked for its symbols: the crate's Rust items are unused here.
use mozjpeg_sys as _;

type Handle = *mut c_void;

// turbojpeg.h of the vendored libjpeg-turbo 2.1 (TurboJPEG API 2).
const PIXEL_RGB: c_int = 0;
const PIXEL_CMYK: c_int = 11;
const COLORSPACE_CMYK: c_int = 3;
const COLORSPACE_YCCK: c_int = 4;
/// A libjpeg warning (corrupt data, a premature end) ends the decode as an error.
const FLAG_STOP_ON_WARNING: c_int = 8192;
/// More than 500 progressive scans is an error: such a file takes quadratic time and no camera
/// writes one.
const FLAG_LIMIT_SCANS: c_int = 32768;

extern "C" {
    fn tjInitDecompress() -> Handle;
    fn tjDestroy(handle: Handle) -> c_int;
    fn tjGetErrorStr2(handle: Handle) -> *mut c_char;
    fn tjDecompressHeader3(
        handle: Handle,
        jpeg: *const u8,
        jpeg_size: c_ulong,
        width: *mut c_int,
        height: *mut c_int,
        subsampling: *mut c_int,
        colorspace: *mut c_int,
    ) -> c_int;
    #[allow(clippy::too_many_arguments)]
    fn tjDecompress2(
        handle: Handle,
        jpeg: *const u8,
        jpeg_size: c_ulong,
        destination: *mut u8,
        width: c_int,
        pitch: c_int,
        height: c_int,
        pixel_format: c_int,
        flags: c_int,
    ) -> c_int;
    // libjpeg-turbo's SIMD dispatch: `jsimd_none.c` answers 0 when the SIMD code was not built.
    fn jsimd_can_idct_islow() -> c_int;
}

pub fn simd_idct() -> bool {
    // SAFETY: a pure query of build-time and CPU capabilities.
    unsafe { jsimd_can_idct_islow() != 0 }
}

/// What the header says, as far as decoding needs it.
pub struct Header {
    pub width: usize,
    pub height: usize,
    /// Adobe CMYK or YCCK: decoded to CMYK, then converted as Pillow does.
    pub cmyk: bool,
}

/// One TurboJPEG decompressor; it is not shared between threads.
pub struct Decompressor(Handle);

impl Drop for Decompressor {
    fn drop(&mut self) {
        // SAFETY: the handle came from tjInitDecompress and is destroyed once.
        unsafe { tjDestroy(self.0) };
    }
}

impl Decompressor {
    pub fn new() -> Result<Self, String> {
        // SAFETY: no arguments; a null result is checked.
        let handle = unsafe { tjInitDecompress() };
        if handle.is_null() {
            return Err("libjpeg-turbo could not allocate a decompressor".into());
        }
        Ok(Self(handle))
    }

    fn last_error(&self) -> String {
        // SAFETY: the handle is live; the message is a NUL-terminated string the handle owns,
        // copied before the next call can change it.
        unsafe {
            let message = tjGetErrorStr2(self.0);
            if message.is_null() {
                return "unknown libjpeg-turbo error".into();
            }
            CStr::from_ptr(message).to_string_lossy().into_owned()
        }
    }

    fn length(jpeg: &[u8]) -> Result<c_ulong, String> {
        c_ulong::try_from(jpeg.len()).map_err(|_| "file too large for libjpeg-turbo".to_string())
    }

    pub fn read_header(&mut self, jpeg: &[u8]) -> Result<Header, String> {
        let (mut width, mut height, mut subsampling, mut colorspace) = (0, 0, 0, 0);
        // SAFETY: `jpeg` is valid for its length, the outputs are live locals.
        let status = unsafe {
            tjDecompressHeader3(
                self.0,
                jpeg.as_ptr(),
                Self::length(jpeg)?,
                &mut width,
                &mut height,
                &mut subsampling,
                &mut colorspace,
            )
        };
        if status != 0 {
            return Err(self.last_error());
        }
        let dimension = |d: c_int| usize::try_from(d).ok().filter(|&d| d > 0);
        match (dimension(width), dimension(height)) {
            (Some(width), Some(height)) => Ok(Header {
                width,
                height,
                cmyk: matches!(colorspace, COLORSPACE_CMYK | COLORSPACE_YCCK),
            }),
            _ => Err(format!("header gives a {width}x{height} image")),
        }
    }

    /// Decodes into `pixels`, which holds exactly width x height x (3, or 4 for CMYK) bytes.
    pub fn decompress(
        &mut self,
        jpeg: &[u8],
        header: &Header,
        pixels: &mut [u8],
    ) -> Result<(), String> {
        let (format, channels) = if header.cmyk {
            (PIXEL_CMYK, 4)
        } else {
            (PIXEL_RGB, 3)
        };
        let (width, height) = (header.width, header.height);
        if pixels.len() != width * height * channels {
            return Err(format!(
                "output holds {} bytes, the image needs {}",
                pixels.len(),
                width * height * channels
            ));
        }
        let as_int =
            |v: usize| c_int::try_from(v).map_err(|_| format!("{v} exceeds libjpeg-turbo's range"));
        // Width and height equal to the image's: no scaling. The defaults are Pillow's: the
        // accurate integer IDCT and fancy upsampling.
        // SAFETY: `jpeg` is valid for its length; `pixels` holds pitch x height bytes, checked
        // above, and libjpeg-turbo writes no more.
        let status = unsafe {
            tjDecompress2(
                self.0,
                jpeg.as_ptr(),
                Self::length(jpeg)?,
                pixels.as_mut_ptr(),
                as_int(width)?,
                as_int(width * channels)?,
                as_int(height)?,
                format,
                FLAG_STOP_ON_WARNING | FLAG_LIMIT_SCANS,
            )
        };
        if status != 0 {
            return Err(self.last_error());
        }
        Ok(())
    }
}
