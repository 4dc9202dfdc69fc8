//! Packed 4:2:2 YUV (two pixels share one U and one V) -> RGB, as cv_bridge converts it:
//! OpenCV's `COLOR_YUV2RGB_UYVY` / `_YUYV`, BT.601 studio range in 20-bit fixed point.

/// Byte order of one two-pixel group.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Packing {
    /// U Y0 V Y1: ROS's `uyvy` (and `yuv422`, its older name).
    Uyvy,
    /// Y0 U Y1 V: ROS's `yuyv` / `yuv422_yuy2` (usb_cam's YUYV).
    Yuyv,
}

impl Packing {
    /// Offsets of U, V, Y0 and Y1 within a four-byte group.
    fn offsets(self) -> [usize; 4] {
        match self {
            Packing::Uyvy => [0, 2, 1, 3],
            Packing::Yuyv => [1, 3, 0, 2],
        }
    }
}

// OpenCV's ITU-R BT.601 coefficients (color_yuv.simd.hpp), scaled by 2^20.
const SHIFT: i32 = 20;
const HALF: i32 = 1 << (SHIFT - 1);
const CY: i32 = 1_220_542;
const CUB: i32 = 2_116_026;
const CUG: i32 = -409_993;
const CVG: i32 = -852_492;
const CVR: i32 = 1_673_527;

fn channel(v: i32) -> u8 {
    (v >> SHIFT).clamp(0, 255) as u8
}

/// Appends the RGB pixels of one row of `width` (even) pixels.
pub fn convert_row(row: &[u8], packing: Packing, out: &mut Vec<u8>) {
    let [u, v, y0, y1] = packing.offsets();
    for group in row.chunks_exact(4) {
        let (uu, vv) = (group[u] as i32 - 128, group[v] as i32 - 128);
        let ruv = HALF + CVR * vv;
        let guv = HALF + CVG * vv + CUG * uu;
        let buv = HALF + CUB * uu;
        for y in [group[y0], group[y1]] {
            let y = (y as i32 - 16).max(0) * CY;
            out.extend_from_slice(&[channel(y + ruv), channel(y + guv), channel(y + buv)]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn studio_range_black_white_and_gray() {
        let mut out = Vec::new();
        // Y = 16 is black, 235 white, U = V = 128 no colour.
        convert_row(&[128, 16, 128, 235], Packing::Uyvy, &mut out);
        assert_eq!(out, [0, 0, 0, 255, 255, 255]);
        out.clear();
        // Y 126: (126 - 16) x 255 / 219 = 128.1.
        convert_row(&[126, 128, 126, 128], Packing::Yuyv, &mut out);
        assert_eq!(out, [128, 128, 128, 128, 128, 128]);
    }

    #[test]
    fn pure_red_in_bt601() {
        // BT.601 studio-range red: Y 81, U 90, V 240.
        let mut out = Vec::new();
        convert_row(&[81, 90, 81, 240], Packing::Yuyv, &mut out);
        assert!(out[0] >= 254 && out[1] <= 1 && out[2] <= 1, "{out:?}");
        assert_eq!(out[..3], out[3..]);
    }
}
