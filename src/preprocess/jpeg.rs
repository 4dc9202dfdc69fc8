//! The RLDS dataset builder's JPEG round trip, as `tf.image.encode_jpeg` (defaults) and
//! `tf.io.decode_image` run it, on libjpeg-turbo itself (built from source by cargo):
//! quality 95, 4:2:0 chroma, the accurate integer DCT to encode; the fast integer IDCT
//! (TensorFlow's own default, `JDCT_IFAST`) and fancy upsampling to decode.

use std::ffi::{c_int, c_void, CStr};
use std::ptr;

use image::RgbImage;
use thiserror::Error;
use turbojpeg_sys as tj;

#[derive(Debug, Error)]
#[error("libjpeg-turbo cannot {action}: {message}")]
pub struct JpegError {
    action: &'static str,
    message: String,
}

/// `tf.image.encode_jpeg`'s defaults that change the encoded pixels.
const QUALITY: c_int = 95;
/// TensorFlow writes 300 dots per inch into the JFIF header; only the header bytes change.
const DENSITY_DPI: c_int = 300;

/// One TurboJPEG instance, destroyed on drop.
struct Handle(tj::tjhandle);

impl Handle {
    fn new(init: tj::TJINIT, action: &'static str) -> Result<Self, JpegError> {
        // SAFETY: tj3Init has no preconditions; a null result is checked.
        let ptr = unsafe { tj::tj3Init(init as c_int) };
        if ptr.is_null() {
            return Err(JpegError {
                action,
                message: "tj3Init failed".into(),
            });
        }
        Ok(Self(ptr))
    }

    fn error(&self, action: &'static str) -> JpegError {
        // SAFETY: the handle is live; TurboJPEG returns a NUL-terminated string it owns.
        let message = unsafe { CStr::from_ptr(tj::tj3GetErrorStr(self.0)) };
        JpegError {
            action,
            message: message.to_string_lossy().into_owned(),
        }
    }

    fn check(&self, status: c_int, action: &'static str) -> Result<(), JpegError> {
        if status == 0 {
            Ok(())
        } else {
            Err(self.error(action))
        }
    }

    fn set(&self, param: tj::TJPARAM, value: c_int) -> Result<(), JpegError> {
        // SAFETY: the handle is live; unknown parameters are reported as errors.
        let status = unsafe { tj::tj3Set(self.0, param as c_int, value) };
        self.check(status, "set a parameter")
    }
}

impl Drop for Handle {
    fn drop(&mut self) {
        // SAFETY: the handle came from tj3Init and is destroyed once.
        unsafe { tj::tj3Destroy(self.0) }
    }
}

/// `tf.image.encode_jpeg(image)` with its defaults.
pub fn encode(image: &RgbImage) -> Result<Vec<u8>, JpegError> {
    let action = "encode the frame";
    let handle = Handle::new(tj::TJINIT_TJINIT_COMPRESS, action)?;
    handle.set(tj::TJPARAM_TJPARAM_QUALITY, QUALITY)?;
    handle.set(tj::TJPARAM_TJPARAM_SUBSAMP, tj::TJSAMP_TJSAMP_420 as c_int)?;
    handle.set(tj::TJPARAM_TJPARAM_FASTDCT, 0)?;
    handle.set(tj::TJPARAM_TJPARAM_DENSITYUNITS, 1)?;
    handle.set(tj::TJPARAM_TJPARAM_XDENSITY, DENSITY_DPI)?;
    handle.set(tj::TJPARAM_TJPARAM_YDENSITY, DENSITY_DPI)?;
    let (width, height) = image.dimensions();
    let mut buf: *mut u8 = ptr::null_mut();
    let mut size: tj::size_t = 0;
    // SAFETY: the source holds width x height packed RGB pixels (pitch 3 x width); TurboJPEG
    // allocates `buf`, which is freed below whatever the status.
    let status = unsafe {
        tj::tj3Compress8(
            handle.0,
            image.as_raw().as_ptr(),
            width as c_int,
            (3 * width) as c_int,
            height as c_int,
            tj::TJPF_TJPF_RGB as c_int,
            &mut buf,
            &mut size,
        )
    };
    let result = handle.check(status, action).map(|()| {
        // SAFETY: on success `buf` holds `size` bytes.
        unsafe { std::slice::from_raw_parts(buf, size as usize) }.to_vec()
    });
    // SAFETY: `buf` is null or was allocated by TurboJPEG.
    unsafe { tj::tj3Free(buf as *mut c_void) };
    result
}

/// `tf.io.decode_image(data, expand_animations=False, dtype=tf.uint8)` for a 3-channel JPEG.
pub fn decode(data: &[u8]) -> Result<RgbImage, JpegError> {
    let action = "decode the frame";
    let handle = Handle::new(tj::TJINIT_TJINIT_DECOMPRESS, action)?;
    // SAFETY: the handle is live and `data` is a readable buffer of its length.
    let status =
        unsafe { tj::tj3DecompressHeader(handle.0, data.as_ptr(), data.len() as tj::size_t) };
    handle.check(status, "read the JPEG header")?;
    // SAFETY: the handle is live.
    let (width, height) = unsafe {
        (
            tj::tj3Get(handle.0, tj::TJPARAM_TJPARAM_JPEGWIDTH as c_int),
            tj::tj3Get(handle.0, tj::TJPARAM_TJPARAM_JPEGHEIGHT as c_int),
        )
    };
    if width <= 0 || height <= 0 {
        return Err(handle.error("read the JPEG size"));
    }
    handle.set(tj::TJPARAM_TJPARAM_FASTDCT, 1)?;
    handle.set(tj::TJPARAM_TJPARAM_FASTUPSAMPLE, 0)?;
    let (width, height) = (width as u32, height as u32);
    let mut pixels = vec![0u8; 3 * width as usize * height as usize];
    // SAFETY: `pixels` holds width x height packed RGB pixels, the size the header gave.
    let status = unsafe {
        tj::tj3Decompress8(
            handle.0,
            data.as_ptr(),
            data.len() as tj::size_t,
            pixels.as_mut_ptr(),
            (3 * width) as c_int,
            tj::TJPF_TJPF_RGB as c_int,
        )
    };
    handle.check(status, action)?;
    RgbImage::from_raw(width, height, pixels).ok_or(JpegError {
        action,
        message: "decoded buffer has the wrong size".into(),
    })
}

/// Encode then decode, as the RLDS builder stored every training frame.
pub fn round_trip(image: &RgbImage) -> Result<RgbImage, JpegError> {
    decode(&encode(image)?)
}
