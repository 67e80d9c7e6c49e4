//! Decoded frames: 8-bit RGB colour and raw 16-bit depth.

/// An 8-bit RGB image, row-major, 3 bytes a pixel.
#[derive(Debug, Clone, PartialEq)]
pub struct ColorImage {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
}

impl ColorImage {
    #[must_use]
    pub fn new(width: u32, height: u32) -> Self {
        Self {
            width,
            height,
            rgb: vec![0; (width as usize) * (height as usize) * 3],
        }
    }

    /// The pixel at (x, y), or `None` outside the image.
    #[must_use]
    pub fn get(&self, x: u32, y: u32) -> Option<[u8; 3]> {
        if x >= self.width || y >= self.height {
            return None;
        }
        let i = ((y as usize) * (self.width as usize) + x as usize) * 3;
        Some([self.rgb[i], self.rgb[i + 1], self.rgb[i + 2]])
    }

    pub fn put(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x < 0 || y < 0 || x >= i64::from(self.width) || y >= i64::from(self.height) {
            return;
        }
        let i = ((y as usize) * (self.width as usize) + x as usize) * 3;
        self.rgb[i..i + 3].copy_from_slice(&c);
    }
}

/// A depth image in raw sensor units; `raw * scale_m` is metres along the
/// optical axis, 0 means no data.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthImage {
    pub width: u32,
    pub height: u32,
    pub raw: Vec<u16>,
    /// Metres per raw unit (the D415 default is 0.001).
    pub scale_m: f64,
}

impl DepthImage {
    /// Raw value at (x, y); 0 outside the image.
    #[must_use]
    pub fn raw_at(&self, x: u32, y: u32) -> u16 {
        if x >= self.width || y >= self.height {
            return 0;
        }
        self.raw[(y as usize) * (self.width as usize) + x as usize]
    }

    /// Share of pixels that carry depth.
    #[must_use]
    pub fn valid_fraction(&self) -> f64 {
        if self.raw.is_empty() {
            return 0.0;
        }
        self.raw.iter().filter(|&&d| d != 0).count() as f64 / self.raw.len() as f64
    }
}
