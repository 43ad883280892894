//! Raster images held in memory: depth maps, colour images and stereo views. No I/O here.

/// The samples of an image, row-major, channels interleaved, in the type they were stored in.
#[derive(Debug, Clone, PartialEq)]
pub enum Pixels {
    U8(Vec<u8>),
    U16(Vec<u16>),
    F32(Vec<f32>),
}

/// A width × height image with 1 (grey), 2 (grey+alpha), 3 (RGB) or 4 (RGBA) channels.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    pub width: usize,
    pub height: usize,
    pub channels: usize,
    pub pixels: Pixels,
}

impl Image {
    /// A single-channel image; `None` when the sample count does not match the size.
    pub fn grey(width: usize, height: usize, pixels: Pixels) -> Option<Image> {
        let img = Image {
            width,
            height,
            channels: 1,
            pixels,
        };
        (img.sample_count() == width * height).then_some(img)
    }

    pub fn sample_count(&self) -> usize {
        match &self.pixels {
            Pixels::U8(v) => v.len(),
            Pixels::U16(v) => v.len(),
            Pixels::F32(v) => v.len(),
        }
    }

    /// Bits per sample: 8, 16 or 32 (float).
    pub fn bit_depth(&self) -> u8 {
        match self.pixels {
            Pixels::U8(_) => 8,
            Pixels::U16(_) => 16,
            Pixels::F32(_) => 32,
        }
    }

    /// Sample `i` (a flat index into the interleaved samples) as f32; exact for 8- and 16-bit values.
    pub fn sample(&self, i: usize) -> f32 {
        match &self.pixels {
            Pixels::U8(v) => v[i] as f32,
            Pixels::U16(v) => v[i] as f32,
            Pixels::F32(v) => v[i],
        }
    }

    /// The first channel of every pixel, as f32 (the depth of a depth map).
    pub fn first_channel(&self) -> Vec<f32> {
        (0..self.width * self.height)
            .map(|p| self.sample(p * self.channels))
            .collect()
    }

    /// Intensity per pixel: grey as is, colour as Rec. 601 luma (what OpenCV's grey conversion uses).
    pub fn luma(&self) -> Vec<f32> {
        if self.channels < 3 {
            return self.first_channel();
        }
        (0..self.width * self.height)
            .map(|p| {
                let b = p * self.channels;
                0.299 * self.sample(b) + 0.587 * self.sample(b + 1) + 0.114 * self.sample(b + 2)
            })
            .collect()
    }

    /// 8-bit RGB per pixel: grey is replicated, 16-bit keeps the high byte, float is clamped from 0..1.
    pub fn rgb8(&self) -> Vec<[u8; 3]> {
        let to8 = |i: usize| -> u8 {
            match &self.pixels {
                Pixels::U8(v) => v[i],
                Pixels::U16(v) => (v[i] >> 8) as u8,
                Pixels::F32(v) => (v[i].clamp(0.0, 1.0) * 255.0).round() as u8,
            }
        };
        (0..self.width * self.height)
            .map(|p| {
                let b = p * self.channels;
                if self.channels >= 3 {
                    [to8(b), to8(b + 1), to8(b + 2)]
                } else {
                    let g = to8(b);
                    [g, g, g]
                }
            })
            .collect()
    }
}
