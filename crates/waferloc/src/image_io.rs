//! Reading images from files or bytes into the grey image the detector reads: PNG, TIFF (8- and
//! 16-bit, kept at full precision), JPEG and BMP; colour is converted to grey.
//!
//! The `image` crate refuses, by default, any image that needs more than 512 MiB to decode; a
//! stitched wafer map easily does. Here the limit is explicit instead: [`DEFAULT_MAX_DECODE_BYTES`]
//! (16 GiB) unless the caller sets another, and an image above it is a clear error, never a
//! silent rejection nor an allocation the machine cannot make.

use std::io::Cursor;
use std::path::{Path, PathBuf};

use image::{DynamicImage, ImageReader, Limits};
use waferloc_features::GrayImage;

/// The default most bytes an image may need to decode.
pub const DEFAULT_MAX_DECODE_BYTES: u64 = 16 << 30;

/// What can go wrong reading an image. Variants from files name the file.
#[derive(Debug, thiserror::Error)]
pub enum ImageError {
    /// The file could not be opened or read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The bytes are not an image of a supported format, or do not decode.
    #[error("{origin}: cannot decode the image: {message}")]
    Decode {
        /// The file, or `<bytes>`.
        origin: String,
        /// The decoder's message.
        message: String,
    },
    /// The image would need more memory than the limit allows.
    #[error("{origin}: the image needs more than {limit} bytes to decode ({message})")]
    TooLarge {
        /// The file, or `<bytes>`.
        origin: String,
        /// The limit, bytes.
        limit: u64,
        /// The decoder's message.
        message: String,
    },
    /// The image has no pixels.
    #[error("{origin}: the image is empty (0 px wide or high)")]
    Empty {
        /// The file, or `<bytes>`.
        origin: String,
    },
}

/// Reads an image file as grey, with the [`DEFAULT_MAX_DECODE_BYTES`] limit.
///
/// ```
/// let err = waferloc::read_image(std::path::Path::new("no/such/eye.png")).unwrap_err();
/// assert!(err.to_string().contains("no/such/eye.png"));
/// ```
pub fn read_image(path: &Path) -> Result<GrayImage, ImageError> {
    read_image_limited(path, DEFAULT_MAX_DECODE_BYTES)
}

/// Reads an image file as grey, refusing one that needs more than `max_bytes` to decode.
pub fn read_image_limited(path: &Path, max_bytes: u64) -> Result<GrayImage, ImageError> {
    let io = |source| ImageError::Io { path: path.to_path_buf(), source };
    let reader = ImageReader::open(path).map_err(io)?.with_guessed_format().map_err(io)?;
    decode(reader, &path.display().to_string(), max_bytes)
}

/// Decodes an image held in memory (any supported format, told by its first bytes).
///
/// ```
/// assert!(waferloc::decode_image(b"not an image", 1 << 20).is_err());
/// ```
pub fn decode_image(bytes: &[u8], max_bytes: u64) -> Result<GrayImage, ImageError> {
    let reader = ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| ImageError::Decode { origin: "<bytes>".into(), message: e.to_string() })?;
    decode(reader, "<bytes>", max_bytes)
}

fn decode<R: std::io::BufRead + std::io::Seek>(
    mut reader: ImageReader<R>,
    origin: &str,
    max_bytes: u64,
) -> Result<GrayImage, ImageError> {
    let mut limits = Limits::default();
    limits.max_alloc = Some(max_bytes);
    reader.limits(limits);
    let img = reader.decode().map_err(|e| match e {
        image::ImageError::Limits(l) => {
            ImageError::TooLarge { origin: origin.to_string(), limit: max_bytes, message: l.to_string() }
        }
        other => ImageError::Decode { origin: origin.to_string(), message: other.to_string() },
    })?;
    let (w, h) = (img.width(), img.height());
    if w == 0 || h == 0 {
        return Err(ImageError::Empty { origin: origin.to_string() });
    }
    let grey = match img {
        DynamicImage::ImageLuma8(g) => GrayImage::from_u8(w, h, g.as_raw()),
        DynamicImage::ImageLuma16(g) => GrayImage::from_u16(w, h, g.as_raw()),
        other => GrayImage::from_u16(w, h, other.to_luma16().as_raw()),
    };
    grey.map_err(|e| ImageError::Decode { origin: origin.to_string(), message: e.to_string() })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn png(img: &DynamicImage) -> Vec<u8> {
        let mut out = Cursor::new(Vec::new());
        img.write_to(&mut out, image::ImageFormat::Png).unwrap();
        out.into_inner()
    }

    #[test]
    fn sixteen_bit_grey_keeps_full_precision_and_colour_becomes_grey() {
        let g16 =
            image::ImageBuffer::<image::Luma<u16>, _>::from_fn(3, 2, |x, y| image::Luma([x as u16 * 1000 + y as u16]));
        let back = decode_image(&png(&DynamicImage::ImageLuma16(g16)), 1 << 20).unwrap();
        assert_eq!(back.get(2, 1), 2001.0);
        let rgb = image::RgbImage::from_pixel(4, 4, image::Rgb([200, 200, 200]));
        let grey = decode_image(&png(&DynamicImage::ImageRgb8(rgb)), 1 << 20).unwrap();
        assert_eq!(grey.get(0, 0), 200.0 * 257.0);
    }

    #[test]
    fn an_image_above_the_limit_is_refused_with_a_clear_error() {
        let big = image::GrayImage::new(2000, 2000);
        let err = decode_image(&png(&DynamicImage::ImageLuma8(big)), 1 << 20).unwrap_err();
        assert!(matches!(err, ImageError::TooLarge { .. }), "{err}");
        assert!(decode_image(&[0x89, b'P', b'N', b'G'], 1 << 20).is_err());
    }
}
