//! AprilTag families as printed: the bitmap of a tag, its frame and its
//! corners. Pure data (the codes are the AprilTag library's, generated
//! into `tag_data.rs`).
//!
//! The tag frame is AprilTag's: origin at the centre, x right, y down as
//! the tag is read, z into the tag (away from a camera that sees it). The
//! tag's size is the side of its border square (`width_at_border` cells),
//! the square whose corners a detector returns, in AprilTag's order:
//! (−s/2, +s/2), (+s/2, +s/2), (+s/2, −s/2), (−s/2, −s/2).

use nalgebra::Point3;
use serde::{Deserialize, Serialize};

/// The layout and first codes of one family.
#[derive(Debug)]
pub struct FamilyData {
    pub name: &'static str,
    pub nbits: u32,
    pub width_at_border: u32,
    pub total_width: u32,
    pub reversed_border: bool,
    pub bit_x: &'static [i32],
    pub bit_y: &'static [i32],
    pub codes: &'static [u64],
}

/// The families pleura reads and renders.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Family {
    #[serde(rename = "tag36h11")]
    Tag36h11,
    #[serde(rename = "tagStandard41h12")]
    TagStandard41h12,
}

impl Family {
    #[must_use]
    pub fn data(self) -> &'static FamilyData {
        match self {
            Self::Tag36h11 => &super::tag_data::TAG36H11,
            Self::TagStandard41h12 => &super::tag_data::TAG_STANDARD_41H12,
        }
    }

    #[must_use]
    pub fn name(self) -> &'static str {
        self.data().name
    }
}

/// A tag as `tag.json` describes it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TagSpec {
    pub family: Family,
    pub id: u32,
    /// The side of the border square (m).
    pub size_m: f64,
}

impl TagSpec {
    pub fn validate(&self) -> Result<(), String> {
        if !(self.size_m.is_finite() && (0.005..=1.0).contains(&self.size_m)) {
            return Err(format!("size_m = {} not in [0.005, 1] m", self.size_m));
        }
        Ok(())
    }

    /// The four corners in the tag frame, in the detector's order.
    #[must_use]
    pub fn corners(&self) -> [Point3<f64>; 4] {
        let h = self.size_m / 2.0;
        [
            Point3::new(-h, h, 0.0),
            Point3::new(h, h, 0.0),
            Point3::new(h, -h, 0.0),
            Point3::new(-h, -h, 0.0),
        ]
    }

    /// Whether the tag is white at (x, y) of its plane (m; the printed
    /// square of `total_width` cells, white paper for a cell around it).
    /// `None` beyond the paper.
    #[must_use]
    pub fn white_at(&self, bitmap: &Bitmap, x: f64, y: f64) -> Option<bool> {
        let cell = self.size_m / f64::from(bitmap.width_at_border);
        let half = f64::from(bitmap.total_width) / 2.0;
        let c = x / cell + half;
        let r = y / cell + half;
        let w = f64::from(bitmap.total_width);
        if c < -1.0 || r < -1.0 || c >= w + 1.0 || r >= w + 1.0 {
            return None;
        }
        if c < 0.0 || r < 0.0 || c >= w || r >= w {
            return Some(true);
        }
        Some(bitmap.white[r as usize * bitmap.total_width as usize + c as usize])
    }
}

/// A tag's cells, row-major from the top-left, white = true.
#[derive(Debug, Clone, PartialEq)]
pub struct Bitmap {
    pub total_width: u32,
    pub width_at_border: u32,
    pub white: Vec<bool>,
}

/// The bitmap of tag `id` (as AprilTag's `apriltag_to_image` draws it);
/// `None` for an id past the codes pleura carries.
#[must_use]
pub fn bitmap(family: Family, id: u32) -> Option<Bitmap> {
    let f = family.data();
    let code = *f.codes.get(id as usize)?;
    let tw = f.total_width as i32;
    let mut white = vec![false; (tw * tw) as usize];
    let mut set = |x: i32, y: i32| {
        if (0..tw).contains(&x) && (0..tw).contains(&y) {
            white[(y * tw + x) as usize] = true;
        }
    };
    let wbw = f.width_at_border as i32 + if f.reversed_border { 0 } else { 2 };
    let wbs = (tw - wbw) / 2;
    for i in 0..wbw - 1 {
        set(wbs + i, wbs);
        set(tw - 1 - wbs, wbs + i);
        set(wbs + i + 1, tw - 1 - wbs);
        set(wbs, wbs + 1 + i);
    }
    let bs = (tw - f.width_at_border as i32) / 2;
    for i in 0..f.nbits {
        if code & (1u64 << (f.nbits - i - 1)) != 0 {
            set(f.bit_x[i as usize] + bs, f.bit_y[i as usize] + bs);
        }
    }
    Some(Bitmap {
        total_width: f.total_width,
        width_at_border: f.width_at_border,
        white,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ascii(b: &Bitmap) -> Vec<String> {
        b.white
            .chunks(b.total_width as usize)
            .map(|r| r.iter().map(|&w| if w { '#' } else { '.' }).collect())
            .collect()
    }

    #[test]
    fn tag36h11_id0_has_its_black_border_and_white_margin() {
        let b = bitmap(Family::Tag36h11, 0).expect("id 0");
        let a = ascii(&b);
        // 10 cells: a white ring outside, a black ring inside it.
        assert_eq!(a[0], "##########");
        assert_eq!(a[9], "##########");
        assert_eq!(&a[1], "#........#");
        assert_eq!(&a[8], "#........#");
        for r in &a[2..8] {
            assert!(r.starts_with("#.") && r.ends_with(".#"), "{r}");
        }
        // 36 data bits, not all one colour.
        let data: usize = a[2..8].iter().map(|r| r[2..8].matches('#').count()).sum();
        assert!((8..=28).contains(&data), "{data}");
        assert!(bitmap(Family::Tag36h11, 30).is_none());
    }

    #[test]
    fn tag_standard_41h12_has_its_reversed_border() {
        let b = bitmap(Family::TagStandard41h12, 0).expect("id 0");
        let a = ascii(&b);
        // 9 cells; the white ring at cells 2..=6, black at 1 and 7 (the
        // quad the detector finds is the 5-cell white border's outside).
        assert_eq!(&a[2][2..7], "#####");
        assert_eq!(&a[6][2..7], "#####");
        assert_eq!(&a[1][1..8], ".......");
        assert_eq!(&a[7][1..8], ".......");
    }
}
