//! PNG output for preview images: 8-bit RGB, one zlib stream compressed with fixed-Huffman
//! deflate and an LZ77 matcher that looks one pixel back and one row up — the two repeats
//! that dominate flat-shaded slice images — so a 512² preview is tens of kilobytes, not the
//! 786 KB of stored blocks. No dependency: CRC-32 and Adler-32 are computed here.

use std::path::Path;

use super::{write_file, IoError};

/// An 8-bit RGB image, rows top to bottom.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RgbImage {
    pub width: u32,
    pub height: u32,
    /// `width * height * 3` bytes.
    pub pixels: Vec<u8>,
}

impl RgbImage {
    pub fn new(width: u32, height: u32) -> Self {
        Self {
            width,
            height,
            pixels: vec![0; width as usize * height as usize * 3],
        }
    }
    pub fn validate(&self) -> Result<(), String> {
        if self.width == 0 || self.height == 0 {
            return Err(format!(
                "image is {}×{}: both sides must be > 0",
                self.width, self.height
            ));
        }
        if self.width > 1 << 16 || self.height > 1 << 16 {
            return Err(format!(
                "image is {}×{}: at most 65536 a side",
                self.width, self.height
            ));
        }
        let want = self.width as usize * self.height as usize * 3;
        if self.pixels.len() != want {
            return Err(format!(
                "image has {} bytes, {}×{} RGB needs {want}",
                self.pixels.len(),
                self.width,
                self.height
            ));
        }
        Ok(())
    }
}

/// Encodes the image as a PNG file in memory.
pub fn png_to_bytes(img: &RgbImage) -> Result<Vec<u8>, String> {
    img.validate()?;
    let stride = img.width as usize * 3;
    // Filter type 0 (none) on every row: the matcher's row-up distance plays the Up filter's role.
    let mut raw = Vec::with_capacity((stride + 1) * img.height as usize);
    for row in img.pixels.chunks_exact(stride) {
        raw.push(0);
        raw.extend_from_slice(row);
    }
    let mut out = Vec::with_capacity(raw.len() / 8 + 1024);
    out.extend_from_slice(b"\x89PNG\r\n\x1a\n");
    let mut ihdr = Vec::with_capacity(13);
    ihdr.extend_from_slice(&img.width.to_be_bytes());
    ihdr.extend_from_slice(&img.height.to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]); // 8 bits, RGB, deflate, adaptive filters, no interlace
    chunk(&mut out, b"IHDR", &ihdr);
    chunk(&mut out, b"IDAT", &zlib(&raw, stride + 1));
    chunk(&mut out, b"IEND", &[]);
    Ok(out)
}

/// Writes the image as a PNG file, atomically.
pub fn write_png(path: &Path, img: &RgbImage) -> Result<(), IoError> {
    let bytes = png_to_bytes(img).map_err(|message| IoError::Content {
        file: super::display_name(path),
        message,
    })?;
    write_file(path, &bytes)
}

fn chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
    out.extend_from_slice(&(data.len() as u32).to_be_bytes());
    let start = out.len();
    out.extend_from_slice(kind);
    out.extend_from_slice(data);
    let crc = crc32(&out[start..]);
    out.extend_from_slice(&crc.to_be_bytes());
}

pub(crate) fn crc32(bytes: &[u8]) -> u32 {
    static TABLE: std::sync::OnceLock<[u32; 256]> = std::sync::OnceLock::new();
    let table = TABLE.get_or_init(|| {
        std::array::from_fn(|n| {
            let mut c = n as u32;
            for _ in 0..8 {
                c = if c & 1 == 1 {
                    0xEDB8_8320 ^ (c >> 1)
                } else {
                    c >> 1
                };
            }
            c
        })
    });
    !bytes.iter().fold(!0u32, |c, &b| {
        table[((c ^ b as u32) & 0xFF) as usize] ^ (c >> 8)
    })
}

pub(crate) fn adler32(bytes: &[u8]) -> u32 {
    let (mut a, mut b) = (1u32, 0u32);
    for block in bytes.chunks(5552) {
        for &x in block {
            a += x as u32;
            b += a;
        }
        a %= 65521;
        b %= 65521;
    }
    (b << 16) | a
}

/// LSB-first bit writer (deflate's bit order).
struct Bits {
    out: Vec<u8>,
    acc: u64,
    n: u32,
}

impl Bits {
    fn put(&mut self, value: u32, bits: u32) {
        self.acc |= (value as u64) << self.n;
        self.n += bits;
        while self.n >= 8 {
            self.out.push(self.acc as u8);
            self.acc >>= 8;
            self.n -= 8;
        }
    }
    /// Huffman codes are sent most significant bit first.
    fn code(&mut self, code: u32, len: u32) {
        let rev = code.reverse_bits() >> (32 - len);
        self.put(rev, len);
    }
    fn finish(mut self) -> Vec<u8> {
        if self.n > 0 {
            self.out.push(self.acc as u8);
        }
        self.out
    }
}

/// Fixed-Huffman literal/length code of symbol `s` (RFC 1951 §3.2.6).
fn lit_code(b: &mut Bits, s: u32) {
    match s {
        0..=143 => b.code(0x30 + s, 8),
        144..=255 => b.code(0x190 + s - 144, 9),
        256..=279 => b.code(s - 256, 7),
        _ => b.code(0xC0 + s - 280, 8),
    }
}

const LEN_BASE: [u16; 29] = [
    3, 4, 5, 6, 7, 8, 9, 10, 11, 13, 15, 17, 19, 23, 27, 31, 35, 43, 51, 59, 67, 83, 99, 115, 131,
    163, 195, 227, 258,
];
const LEN_EXTRA: [u8; 29] = [
    0, 0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 2, 2, 3, 3, 3, 3, 4, 4, 4, 4, 5, 5, 5, 5, 0,
];
const DIST_BASE: [u16; 30] = [
    1, 2, 3, 4, 5, 7, 9, 13, 17, 25, 33, 49, 65, 97, 129, 193, 257, 385, 513, 769, 1025, 1537,
    2049, 3073, 4097, 6145, 8193, 12289, 16385, 24577,
];
const DIST_EXTRA: [u8; 30] = [
    0, 0, 0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 5, 5, 6, 6, 7, 7, 8, 8, 9, 9, 10, 10, 11, 11, 12, 12, 13,
    13,
];

fn emit_match(b: &mut Bits, len: usize, dist: usize) {
    let li = LEN_BASE
        .iter()
        .rposition(|&x| x as usize <= len)
        .unwrap_or(0);
    lit_code(b, 257 + li as u32);
    b.put((len - LEN_BASE[li] as usize) as u32, LEN_EXTRA[li] as u32);
    let di = DIST_BASE
        .iter()
        .rposition(|&x| x as usize <= dist)
        .unwrap_or(0);
    b.code(di as u32, 5);
    b.put(
        (dist - DIST_BASE[di] as usize) as u32,
        DIST_EXTRA[di] as u32,
    );
}

/// zlib stream (deflate, one fixed-Huffman block) of `data`; `row` is the byte distance of the
/// row above, tried as a match source beside one pixel (3 bytes) back.
fn zlib(data: &[u8], row: usize) -> Vec<u8> {
    let mut b = Bits {
        out: vec![0x78, 0x01],
        acc: 0,
        n: 0,
    };
    b.put(1, 1); // final block
    b.put(1, 2); // fixed Huffman
    let run = |i: usize, d: usize| {
        let max = (data.len() - i).min(258);
        (0..max)
            .take_while(|&k| data[i + k] == data[i + k - d])
            .count()
    };
    let mut i = 0;
    while i < data.len() {
        let mut best = (0usize, 0usize);
        for d in [3usize, row] {
            if d <= i && d <= 32768 {
                let l = run(i, d);
                if l > best.0 {
                    best = (l, d);
                }
            }
        }
        if best.0 >= 3 {
            emit_match(&mut b, best.0, best.1);
            i += best.0;
        } else {
            lit_code(&mut b, data[i] as u32);
            i += 1;
        }
    }
    lit_code(&mut b, 256);
    let mut out = b.finish();
    out.extend_from_slice(&adler32(data).to_be_bytes());
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A minimal inflater for fixed-Huffman and stored blocks (what `zlib` writes), so the test
    /// checks the bit stream against the RFC 1951 decoding rules rather than against itself.
    fn inflate(z: &[u8]) -> Vec<u8> {
        assert_eq!(z[0] & 0x0F, 8, "zlib method must be deflate");
        assert_eq!(
            ((z[0] as u16) << 8 | z[1] as u16) % 31,
            0,
            "zlib header check"
        );
        let data = &z[2..z.len() - 4];
        let mut pos = 0usize; // bit position
        let bit = |pos: &mut usize| {
            let v = (data[*pos / 8] >> (*pos % 8)) & 1;
            *pos += 1;
            v as u32
        };
        let bits = |pos: &mut usize, n: u32| (0..n).fold(0u32, |acc, k| acc | bit(pos) << k);
        let huff = |pos: &mut usize, n: u32| (0..n).fold(0u32, |acc, _| acc << 1 | bit(pos));
        let mut out = Vec::new();
        loop {
            let last = bit(&mut pos);
            let kind = bits(&mut pos, 2);
            assert_eq!(kind, 1, "only fixed-Huffman blocks are expected");
            loop {
                // Fixed code: read 7 bits, extend to 8 or 9 as the ranges require.
                let mut c = huff(&mut pos, 7);
                let sym = if c <= 0x17 {
                    256 + c
                } else {
                    c = c << 1 | bit(&mut pos);
                    if (0x30..=0xBF).contains(&c) {
                        c - 0x30
                    } else if (0xC0..=0xC7).contains(&c) {
                        280 + c - 0xC0
                    } else {
                        c = c << 1 | bit(&mut pos);
                        144 + c - 0x190
                    }
                };
                match sym {
                    0..=255 => out.push(sym as u8),
                    256 => break,
                    _ => {
                        let li = (sym - 257) as usize;
                        let len =
                            LEN_BASE[li] as usize + bits(&mut pos, LEN_EXTRA[li] as u32) as usize;
                        let di = huff(&mut pos, 5) as usize;
                        let dist =
                            DIST_BASE[di] as usize + bits(&mut pos, DIST_EXTRA[di] as u32) as usize;
                        for _ in 0..len {
                            out.push(out[out.len() - dist]);
                        }
                    }
                }
            }
            if last == 1 {
                break;
            }
        }
        assert_eq!(adler32(&out).to_be_bytes(), z[z.len() - 4..], "adler32");
        out
    }

    fn image(w: u32, h: u32) -> RgbImage {
        let mut img = RgbImage::new(w, h);
        for y in 0..h {
            for x in 0..w {
                let i = ((y * w + x) * 3) as usize;
                // Flat bands (long matches) with a noisy stripe (literals).
                let noisy = (x / 7 + y / 5) % 4 == 0;
                let v = if noisy {
                    (x * 31 + y * 17) as u8 ^ (x as u8) << 3
                } else {
                    (y / 9) as u8 * 40
                };
                img.pixels[i] = v;
                img.pixels[i + 1] = v.wrapping_add(x as u8 / 16);
                img.pixels[i + 2] = 255 - v;
            }
        }
        img
    }

    #[test]
    fn png_round_trips_through_an_independent_inflater() {
        for (w, h) in [(1, 1), (3, 2), (97, 61), (300, 200)] {
            let img = image(w, h);
            let png = png_to_bytes(&img).unwrap();
            assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
            // Walk the chunks, checking lengths and CRCs.
            let mut p = 8;
            let mut idat = Vec::new();
            let mut kinds = Vec::new();
            while p < png.len() {
                let len = u32::from_be_bytes(png[p..p + 4].try_into().unwrap()) as usize;
                let kind = &png[p + 4..p + 8];
                let body = &png[p + 8..p + 8 + len];
                let crc = u32::from_be_bytes(png[p + 8 + len..p + 12 + len].try_into().unwrap());
                assert_eq!(crc32(&png[p + 4..p + 8 + len]), crc);
                if kind == b"IHDR" {
                    assert_eq!(u32::from_be_bytes(body[0..4].try_into().unwrap()), w);
                    assert_eq!(u32::from_be_bytes(body[4..8].try_into().unwrap()), h);
                }
                if kind == b"IDAT" {
                    idat.extend_from_slice(body);
                }
                kinds.push(String::from_utf8_lossy(kind).to_string());
                p += 12 + len;
            }
            assert_eq!(kinds, ["IHDR", "IDAT", "IEND"]);
            let raw = inflate(&idat);
            let stride = w as usize * 3;
            assert_eq!(raw.len(), (stride + 1) * h as usize);
            for (r, row) in raw.chunks_exact(stride + 1).enumerate() {
                assert_eq!(row[0], 0);
                assert_eq!(
                    &row[1..],
                    &img.pixels[r * stride..(r + 1) * stride],
                    "row {r}"
                );
            }
        }
    }

    #[test]
    fn flat_images_compress_and_bad_sizes_are_errors() {
        let mut img = RgbImage::new(512, 512);
        img.pixels.iter_mut().for_each(|p| *p = 200);
        let n = png_to_bytes(&img).unwrap().len();
        assert!(n < 20_000, "flat 512² image took {n} bytes");
        assert!(png_to_bytes(&RgbImage::new(0, 4))
            .unwrap_err()
            .contains("> 0"));
        let bad = RgbImage {
            width: 2,
            height: 2,
            pixels: vec![0; 5],
        };
        assert!(png_to_bytes(&bad).unwrap_err().contains("needs 12"));
    }

    #[test]
    fn checksums_match_known_values() {
        assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
        assert_eq!(adler32(b"Wikipedia"), 0x11E6_0398);
    }
}
