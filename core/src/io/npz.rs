//! NumPy `.npz` archives: a zip of `.npy` members, as `numpy.savez` writes them. The writer stores
//! (no compression, CRC-32 checked by readers); the reader takes stored and deflated members
//! (`savez_compressed`), checks every CRC, and names the member and dimension that is wrong.

use alloc::collections::BTreeMap;
use alloc::format;
use alloc::string::{String, ToString};
use alloc::vec::Vec;

use super::npy::{self, Array, Dtype};
use super::FormatError;

const FMT: &str = "NPZ";

fn malformed(what: impl Into<String>) -> FormatError {
    FormatError::Malformed { format: FMT, what: what.into() }
}

/// CRC-32 (IEEE, as zip uses).
pub fn crc32(data: &[u8]) -> u32 {
    static TABLE: [u32; 256] = {
        let mut t = [0u32; 256];
        let mut i = 0;
        while i < 256 {
            let mut c = i as u32;
            let mut k = 0;
            while k < 8 {
                c = if c & 1 != 0 { 0xEDB8_8320 ^ (c >> 1) } else { c >> 1 };
                k += 1;
            }
            t[i] = c;
            i += 1;
        }
        t
    };
    let mut c = !0u32;
    for &b in data {
        c = TABLE[((c ^ u32::from(b)) & 0xff) as usize] ^ (c >> 8);
    }
    !c
}

/// Builds an `.npz` archive in memory.
#[derive(Default)]
pub struct NpzWriter {
    members: Vec<(String, Vec<u8>)>,
}

impl NpzWriter {
    /// An empty archive.
    pub fn new() -> Self {
        Self::default()
    }

    /// Add array `name` (stored as `name.npy`; `numpy.load(f)[name]` reads it).
    pub fn add(&mut self, name: &str, a: &Array) -> &mut Self {
        self.members.push((format!("{name}.npy"), npy::write(a)));
        self
    }

    /// Add member `name.npy` with `bytes` as they are (not checked: for tools and tests that write
    /// a member the way another program might have).
    pub fn add_raw(&mut self, name: &str, bytes: Vec<u8>) -> &mut Self {
        self.members.push((format!("{name}.npy"), bytes));
        self
    }

    /// Add an f32 array.
    pub fn f32(&mut self, name: &str, shape: &[usize], v: &[f32]) -> &mut Self {
        self.add(name, &Array::from_f32(shape, v))
    }

    /// Add a u8 array.
    pub fn u8(&mut self, name: &str, shape: &[usize], v: &[u8]) -> &mut Self {
        self.add(name, &Array::from_u8(shape, v))
    }

    /// The archive's bytes.
    pub fn finish(&self) -> Vec<u8> {
        let mut out = Vec::new();
        let mut central = Vec::new();
        // 1980-01-01 00:00, so that the same arrays give the same bytes.
        let (time, date) = (0u16, (1 << 5) | 1);
        for (name, data) in &self.members {
            let offset = out.len() as u32;
            let crc = crc32(data);
            let size = data.len() as u32;
            let local = |buf: &mut Vec<u8>, central: bool| {
                buf.extend_from_slice(if central {
                    &[0x50, 0x4b, 0x01, 0x02]
                } else {
                    &[0x50, 0x4b, 0x03, 0x04]
                });
                if central {
                    buf.extend_from_slice(&20u16.to_le_bytes()); // made by
                }
                for v in [20u16, 0, 0, time, date] {
                    buf.extend_from_slice(&v.to_le_bytes()); // needed, flags, stored, time, date
                }
                for v in [crc, size, size] {
                    buf.extend_from_slice(&v.to_le_bytes());
                }
                buf.extend_from_slice(&(name.len() as u16).to_le_bytes());
                buf.extend_from_slice(&0u16.to_le_bytes()); // extra
                if central {
                    for v in [0u16, 0, 0] {
                        buf.extend_from_slice(&v.to_le_bytes()); // comment, disk, internal attr
                    }
                    buf.extend_from_slice(&0u32.to_le_bytes()); // external attr
                    buf.extend_from_slice(&offset.to_le_bytes());
                }
                buf.extend_from_slice(name.as_bytes());
            };
            local(&mut out, false);
            out.extend_from_slice(data);
            local(&mut central, true);
        }
        let cd_offset = out.len() as u32;
        out.extend_from_slice(&central);
        out.extend_from_slice(&[0x50, 0x4b, 0x05, 0x06, 0, 0, 0, 0]);
        let n = self.members.len() as u16;
        out.extend_from_slice(&n.to_le_bytes());
        out.extend_from_slice(&n.to_le_bytes());
        out.extend_from_slice(&(central.len() as u32).to_le_bytes());
        out.extend_from_slice(&cd_offset.to_le_bytes());
        out.extend_from_slice(&0u16.to_le_bytes());
        out
    }
}

/// A read `.npz` archive: arrays by name (member name without `.npy`).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Npz {
    /// The arrays.
    pub arrays: BTreeMap<String, Array>,
}

fn u16_at(b: &[u8], i: usize) -> Result<u16, FormatError> {
    b.get(i..i + 2).map(|s| u16::from_le_bytes([s[0], s[1]])).ok_or_else(|| truncated("zip record"))
}
fn u32_at(b: &[u8], i: usize) -> Result<u32, FormatError> {
    b.get(i..i + 4)
        .map(|s| u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
        .ok_or_else(|| truncated("zip record"))
}
fn truncated(what: &str) -> FormatError {
    FormatError::Truncated { format: FMT, what: what.to_string() }
}

impl Npz {
    /// Parse an archive.
    pub fn read(bytes: &[u8]) -> Result<Npz, FormatError> {
        // End of central directory: the last `PK\x05\x06` within the final 64 KiB + 22 bytes.
        let lo = bytes.len().saturating_sub(22 + 65_535);
        let eocd = (lo..bytes.len().saturating_sub(21))
            .rev()
            .find(|&i| bytes[i..i + 4] == [0x50, 0x4b, 0x05, 0x06])
            .ok_or_else(|| malformed("no zip end-of-central-directory record (not an .npz file?)"))?;
        let count = usize::from(u16_at(bytes, eocd + 10)?);
        let mut p = u32_at(bytes, eocd + 16)? as usize;
        let mut arrays = BTreeMap::new();
        for _ in 0..count {
            if u32_at(bytes, p)? != 0x0201_4b50 {
                return Err(malformed(format!("bad central directory entry at byte {p}")));
            }
            let method = u16_at(bytes, p + 10)?;
            let crc = u32_at(bytes, p + 16)?;
            let csize = u32_at(bytes, p + 20)? as usize;
            let usize_ = u32_at(bytes, p + 24)? as usize;
            let (nlen, xlen, clen) = (
                usize::from(u16_at(bytes, p + 28)?),
                usize::from(u16_at(bytes, p + 30)?),
                usize::from(u16_at(bytes, p + 32)?),
            );
            let local = u32_at(bytes, p + 42)? as usize;
            let name = core::str::from_utf8(
                bytes.get(p + 46..p + 46 + nlen).ok_or_else(|| truncated("member name"))?,
            )
            .map_err(|_| malformed("member name is not UTF-8"))?
            .to_string();
            p += 46 + nlen + xlen + clen;
            if u32_at(bytes, local)? != 0x0403_4b50 {
                return Err(malformed(format!("member {name}: bad local header")));
            }
            let start = local
                + 30
                + usize::from(u16_at(bytes, local + 26)?)
                + usize::from(u16_at(bytes, local + 28)?);
            let raw =
                bytes.get(start..start + csize).ok_or_else(|| truncated(&format!("member {name} data")))?;
            let data = match method {
                0 => raw.to_vec(),
                8 => miniz_oxide::inflate::decompress_to_vec(raw)
                    .map_err(|e| malformed(format!("member {name}: deflate error {:?}", e.status)))?,
                m => return Err(malformed(format!("member {name}: unsupported compression method {m}"))),
            };
            if data.len() != usize_ {
                return Err(malformed(format!(
                    "member {name}: {} bytes, directory says {usize_}",
                    data.len()
                )));
            }
            if crc32(&data) != crc {
                return Err(malformed(format!("member {name}: CRC-32 mismatch (corrupt file)")));
            }
            let key = name.strip_suffix(".npy").unwrap_or(&name).to_string();
            let a = npy::read(&data).map_err(|e| malformed(format!("member {name}: {e}")))?;
            arrays.insert(key, a);
        }
        Ok(Npz { arrays })
    }

    /// Array `name` with `dtype` and a shape matching `expected` (`None` = any size in that
    /// dimension); the error names the array and the dimension.
    pub fn get(&self, name: &str, dtype: Dtype, expected: &[Option<usize>]) -> Result<&Array, FormatError> {
        let a = self.arrays.get(name).ok_or_else(|| malformed(format!("array '{name}' is missing")))?;
        if a.dtype != dtype {
            return Err(malformed(format!(
                "array '{name}' has dtype {}, expected {}",
                a.dtype.descr(),
                dtype.descr()
            )));
        }
        if a.shape.len() != expected.len() {
            return Err(malformed(format!(
                "array '{name}' has {} dimensions {:?}, expected {}",
                a.shape.len(),
                a.shape,
                expected.len()
            )));
        }
        for (d, (&got, want)) in a.shape.iter().zip(expected).enumerate() {
            if let Some(w) = want {
                if got != *w {
                    return Err(malformed(format!(
                        "array '{name}' has shape {:?}: dimension {d} is {got}, expected {w}",
                        a.shape
                    )));
                }
            }
        }
        Ok(a)
    }

    /// f32 values of `name` (see [`Npz::get`]) and its shape.
    pub fn f32(&self, name: &str, expected: &[Option<usize>]) -> Result<(Vec<f32>, Vec<usize>), FormatError> {
        let a = self.get(name, Dtype::F32, expected)?;
        Ok((a.to_f32()?, a.shape.clone()))
    }

    /// u8 values of `name` (see [`Npz::get`]) and its shape.
    pub fn u8(&self, name: &str, expected: &[Option<usize>]) -> Result<(Vec<u8>, Vec<usize>), FormatError> {
        let a = self.get(name, Dtype::U8, expected)?;
        Ok((a.to_u8()?, a.shape.clone()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32_known_value() {
        assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
    }

    #[test]
    fn round_trip_and_shape_errors_name_the_array() {
        let mut w = NpzWriter::new();
        w.f32("actions", &[2, 3], &[0.1, 0.2, 0.3, 0.4, 0.5, 0.6]).u8("objects", &[4], &[0, 0, 1, 1]);
        let bytes = w.finish();
        let z = Npz::read(&bytes).unwrap();
        assert_eq!(z.f32("actions", &[None, Some(3)]).unwrap().0[4], 0.5);
        assert_eq!(z.u8("objects", &[Some(4)]).unwrap().0, [0, 0, 1, 1]);
        let e = z.f32("actions", &[None, Some(26)]).unwrap_err().to_string();
        assert!(e.contains("'actions'") && e.contains("dimension 1 is 3, expected 26"), "{e}");
        assert!(z.f32("objects", &[None]).unwrap_err().to_string().contains("dtype |u1"));
        assert!(z.f32("qpos", &[None]).unwrap_err().to_string().contains("'qpos' is missing"));
        // Same arrays, same bytes.
        assert_eq!(w.finish(), bytes);
    }

    #[test]
    fn corruption_is_detected() {
        let mut w = NpzWriter::new();
        w.f32("x", &[64], &[1.5; 64]);
        let mut bytes = w.finish();
        bytes[200] ^= 0xff;
        assert!(Npz::read(&bytes).unwrap_err().to_string().contains("CRC-32"));
        assert!(Npz::read(&bytes[..50]).is_err());
        assert!(Npz::read(b"not a zip").unwrap_err().to_string().contains("end-of-central-directory"));
    }

    #[test]
    fn reads_what_numpy_savez_compressed_wrote() {
        // np.savez_compressed(f, x=np.arange(12, dtype=np.float32).reshape(3, 4), y=np.array([1, 2], dtype=np.uint8))
        let z = Npz::read(include_bytes!("testdata/numpy_savez_compressed.npz")).unwrap();
        let (x, shape) = z.f32("x", &[Some(3), Some(4)]).unwrap();
        assert_eq!(shape, [3, 4]);
        assert_eq!(x, (0..12).map(|i| i as f32).collect::<Vec<_>>());
        assert_eq!(z.u8("y", &[Some(2)]).unwrap().0, [1, 2]);
    }

    #[test]
    fn reads_deflated_members() {
        let payload = npy::write(&Array::from_f32(&[100], &[2.0; 100]));
        let deflated = miniz_oxide::deflate::compress_to_vec(&payload, 6);
        // Build a one-member archive with method 8 by hand.
        let name = b"y.npy";
        let mut b = Vec::new();
        b.extend_from_slice(&[0x50, 0x4b, 0x03, 0x04, 20, 0, 0, 0, 8, 0, 0, 0, 0x21, 0]);
        b.extend_from_slice(&crc32(&payload).to_le_bytes());
        b.extend_from_slice(&(deflated.len() as u32).to_le_bytes());
        b.extend_from_slice(&(payload.len() as u32).to_le_bytes());
        b.extend_from_slice(&(name.len() as u16).to_le_bytes());
        b.extend_from_slice(&[0, 0]);
        b.extend_from_slice(name);
        b.extend_from_slice(&deflated);
        let cd = b.len() as u32;
        b.extend_from_slice(&[0x50, 0x4b, 0x01, 0x02, 20, 0, 20, 0, 0, 0, 8, 0, 0, 0, 0x21, 0]);
        b.extend_from_slice(&crc32(&payload).to_le_bytes());
        b.extend_from_slice(&(deflated.len() as u32).to_le_bytes());
        b.extend_from_slice(&(payload.len() as u32).to_le_bytes());
        b.extend_from_slice(&(name.len() as u16).to_le_bytes());
        b.extend_from_slice(&[0; 12]);
        b.extend_from_slice(&0u32.to_le_bytes());
        b.extend_from_slice(name);
        let cd_len = b.len() as u32 - cd;
        b.extend_from_slice(&[0x50, 0x4b, 0x05, 0x06, 0, 0, 0, 0, 1, 0, 1, 0]);
        b.extend_from_slice(&cd_len.to_le_bytes());
        b.extend_from_slice(&cd.to_le_bytes());
        b.extend_from_slice(&[0, 0]);
        let z = Npz::read(&b).unwrap();
        assert_eq!(z.f32("y", &[Some(100)]).unwrap().0, [2.0; 100]);
    }
}
