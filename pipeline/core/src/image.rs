//! A fixed-capacity RGB8 image buffer that never reallocates after construction.

/// Why an image could not take a new size.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("{width}x{height} does not fit a buffer made for at most {capacity} pixels")]
pub struct CapacityError {
    /// Width asked for.
    pub width: u32,
    /// Height asked for.
    pub height: u32,
    /// Pixels the buffer holds at most.
    pub capacity: usize,
}

/// RGB8, row-major, tightly packed. The backing storage is allocated once, at the largest size
/// the buffer will ever hold; [`RgbImage::set_size`] only changes the view.
#[derive(Debug, Clone)]
pub struct RgbImage {
    width: u32,
    height: u32,
    data: Vec<u8>,
    capacity_px: usize,
}

impl RgbImage {
    /// An empty image able to hold `max_pixels` pixels without allocating again.
    pub fn with_capacity(max_pixels: usize) -> Self {
        Self { width: 0, height: 0, data: touched_empty(max_pixels * 3, 0), capacity_px: max_pixels }
    }

    /// A black image of the given size, exactly that large.
    pub fn new(width: u32, height: u32) -> Self {
        let mut img = Self::with_capacity(width as usize * height as usize);
        // Cannot fail: the capacity was made for exactly this size.
        let _ = img.set_size(width, height);
        img
    }

    /// Changes the size, keeping the allocation; new bytes are zero. Fails when it does not fit.
    pub fn set_size(&mut self, width: u32, height: u32) -> Result<(), CapacityError> {
        let px = width as usize * height as usize;
        if px > self.capacity_px {
            return Err(CapacityError { width, height, capacity: self.capacity_px });
        }
        self.width = width;
        self.height = height;
        self.data.resize(px * 3, 0);
        Ok(())
    }

    /// Width in pixels.
    pub fn width(&self) -> u32 {
        self.width
    }
    /// Height in pixels.
    pub fn height(&self) -> u32 {
        self.height
    }
    /// Largest number of pixels this buffer holds.
    pub fn capacity_pixels(&self) -> usize {
        self.capacity_px
    }
    /// True when the image has no pixels.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }
    /// The pixels, `3 * width * height` bytes.
    pub fn as_bytes(&self) -> &[u8] {
        &self.data
    }
    /// The pixels, mutable.
    pub fn as_bytes_mut(&mut self) -> &mut [u8] {
        &mut self.data
    }
    /// One row of `3 * width` bytes.
    pub fn row(&self, y: u32) -> &[u8] {
        let w = self.width as usize * 3;
        &self.data[y as usize * w..(y as usize + 1) * w]
    }
    /// One pixel; panics when out of bounds (callers index inside the image they sized).
    pub fn pixel(&self, x: u32, y: u32) -> [u8; 3] {
        let i = (y as usize * self.width as usize + x as usize) * 3;
        [self.data[i], self.data[i + 1], self.data[i + 2]]
    }
    /// Copies `other` into this buffer (sizes it to match). Fails when it does not fit.
    pub fn copy_from(&mut self, other: &RgbImage) -> Result<(), CapacityError> {
        self.set_size(other.width, other.height)?;
        self.data.copy_from_slice(&other.data);
        Ok(())
    }
}

/// `n` copies of `zero` in a vector whose pages are all written now, so that the first frames
/// do not stall on page faults (`vec![0; n]` may map untouched zero pages instead).
#[allow(clippy::slow_vector_initialization)] // The writes are the point.
pub fn touched<T: Clone>(n: usize, zero: T) -> Vec<T> {
    let mut v = Vec::with_capacity(n);
    v.resize(n, zero);
    v
}

/// An empty vector with room for `n` values whose pages are already touched.
pub fn touched_empty<T: Clone>(n: usize, zero: T) -> Vec<T> {
    let mut v = touched(n, zero);
    v.clear();
    v
}

/// Integer BT.601 luma of one RGB8 pixel.
#[inline]
pub fn luma(r: u8, g: u8, b: u8) -> u8 {
    ((77 * u32::from(r) + 150 * u32::from(g) + 29 * u32::from(b) + 128) >> 8) as u8
}
