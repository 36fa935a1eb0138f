//! PLY point clouds: writes binary little-endian `x y z` (float) with an optional `label` (uchar);
//! reads ASCII and binary little-endian vertex elements with float or double coordinates.

use alloc::format;
use alloc::string::{String, ToString};
use alloc::vec::Vec;

use super::FormatError;

const FMT: &str = "PLY";

fn malformed(what: impl Into<String>) -> FormatError {
    FormatError::Malformed { format: FMT, what: what.into() }
}

/// A point cloud: positions and, optionally, one label per point (object id or hand flag).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PointCloud {
    /// Point positions.
    pub points: Vec<[f32; 3]>,
    /// One label per point, or empty.
    pub labels: Vec<u8>,
}

/// Encode a cloud as binary little-endian PLY.
pub fn write(cloud: &PointCloud) -> Vec<u8> {
    let with_labels = !cloud.labels.is_empty();
    let mut header = String::from("ply\nformat binary_little_endian 1.0\ncomment dexdeform-rs ");
    header.push_str(crate::VERSION);
    header.push_str(&format!("\nelement vertex {}\n", cloud.points.len()));
    header.push_str("property float x\nproperty float y\nproperty float z\n");
    if with_labels {
        header.push_str("property uchar label\n");
    }
    header.push_str("end_header\n");
    let mut out = header.into_bytes();
    out.reserve(cloud.points.len() * (12 + usize::from(with_labels)));
    for (i, p) in cloud.points.iter().enumerate() {
        for c in p {
            out.extend_from_slice(&c.to_le_bytes());
        }
        if with_labels {
            out.push(cloud.labels[i]);
        }
    }
    out
}

#[derive(Clone, Copy, PartialEq, Debug)]
enum Ty {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Ty {
    fn parse(s: &str) -> Option<Ty> {
        Some(match s {
            "char" | "int8" => Ty::I8,
            "uchar" | "uint8" => Ty::U8,
            "short" | "int16" => Ty::I16,
            "ushort" | "uint16" => Ty::U16,
            "int" | "int32" => Ty::I32,
            "uint" | "uint32" => Ty::U32,
            "float" | "float32" => Ty::F32,
            "double" | "float64" => Ty::F64,
            _ => return None,
        })
    }
    fn size(self) -> usize {
        match self {
            Ty::I8 | Ty::U8 => 1,
            Ty::I16 | Ty::U16 => 2,
            Ty::I32 | Ty::U32 | Ty::F32 => 4,
            Ty::F64 => 8,
        }
    }
    fn read_le(self, b: &[u8]) -> f64 {
        match self {
            Ty::I8 => f64::from(b[0] as i8),
            Ty::U8 => f64::from(b[0]),
            Ty::I16 => f64::from(i16::from_le_bytes([b[0], b[1]])),
            Ty::U16 => f64::from(u16::from_le_bytes([b[0], b[1]])),
            Ty::I32 => f64::from(i32::from_le_bytes([b[0], b[1], b[2], b[3]])),
            Ty::U32 => f64::from(u32::from_le_bytes([b[0], b[1], b[2], b[3]])),
            Ty::F32 => f64::from(f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
            Ty::F64 => f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]),
        }
    }
}

struct Element {
    name: String,
    count: usize,
    props: Vec<(String, Ty)>,
}

/// Decode a PLY file. Only the `vertex` element is kept: properties `x`, `y`, `z` (required) and
/// `label` (optional). Non-finite coordinates are rejected with the vertex index.
pub fn read(bytes: &[u8]) -> Result<PointCloud, FormatError> {
    let end = find_header_end(bytes).ok_or_else(|| malformed("no `end_header` line"))?;
    let header = core::str::from_utf8(&bytes[..end]).map_err(|_| malformed("header is not UTF-8"))?;
    let mut lines = header.lines();
    if lines.next().map(str::trim) != Some("ply") {
        return Err(malformed("first line is not `ply`"));
    }
    let mut ascii = None;
    let mut elements: Vec<Element> = Vec::new();
    for line in lines {
        let mut w = line.split_whitespace();
        match w.next() {
            Some("format") => {
                ascii = Some(match w.next() {
                    Some("ascii") => true,
                    Some("binary_little_endian") => false,
                    Some(other) => return Err(malformed(format!("unsupported format `{other}`"))),
                    None => return Err(malformed("empty `format` line")),
                })
            }
            Some("element") => {
                let name = w.next().ok_or_else(|| malformed("element without a name"))?.to_string();
                let count = w
                    .next()
                    .and_then(|c| c.parse().ok())
                    .ok_or_else(|| malformed(format!("element `{name}` has no valid count")))?;
                elements.push(Element { name, count, props: Vec::new() });
            }
            Some("property") => {
                let el = elements.last_mut().ok_or_else(|| malformed("property before any element"))?;
                let t = w.next().ok_or_else(|| malformed("property without a type"))?;
                if t == "list" {
                    return Err(malformed(format!(
                        "list property in element `{}` is not supported",
                        el.name
                    )));
                }
                let ty = Ty::parse(t).ok_or_else(|| malformed(format!("unknown property type `{t}`")))?;
                let name = w.next().ok_or_else(|| malformed("property without a name"))?.to_string();
                el.props.push((name, ty));
            }
            _ => {}
        }
    }
    let ascii = ascii.ok_or_else(|| malformed("no `format` line"))?;
    let mut body = &bytes[end..];
    let mut text_tokens = if ascii {
        Some(core::str::from_utf8(body).map_err(|_| malformed("ASCII body is not UTF-8"))?.split_whitespace())
    } else {
        None
    };
    let mut cloud = PointCloud::default();
    for el in &elements {
        let idx = |n: &str| el.props.iter().position(|(p, _)| p == n);
        let is_vertex = el.name == "vertex";
        let (ix, iy, iz, il) = (idx("x"), idx("y"), idx("z"), idx("label"));
        if is_vertex && (ix.is_none() || iy.is_none() || iz.is_none()) {
            return Err(malformed("vertex element lacks one of the properties x, y, z"));
        }
        if el.props.is_empty() {
            // Rows without properties hold no bytes: nothing to read, however many the count says
            // (a count of 2^64 − 1 would otherwise spin through empty rows).
            continue;
        }
        if text_tokens.is_none() {
            let row: usize = el.props.iter().map(|(_, ty)| ty.size()).sum();
            if el.count.checked_mul(row).is_none_or(|n| n > body.len()) {
                return Err(FormatError::Truncated {
                    format: FMT,
                    what: format!(
                        "element `{}`: {} rows of {row} bytes, {} bytes left in the file",
                        el.name,
                        el.count,
                        body.len()
                    ),
                });
            }
        }
        let mut vals = alloc::vec![0.0f64; el.props.len()];
        for v in 0..el.count {
            for (k, (pname, ty)) in el.props.iter().enumerate() {
                vals[k] = if let Some(tok) = text_tokens.as_mut() {
                    let t = tok.next().ok_or_else(|| FormatError::Truncated {
                        format: FMT,
                        what: format!("{} {v} property {pname}", el.name),
                    })?;
                    t.parse::<f64>()
                        .map_err(|_| malformed(format!("{} {v} property {pname}: `{t}`", el.name)))?
                } else {
                    let n = ty.size();
                    if body.len() < n {
                        return Err(FormatError::Truncated {
                            format: FMT,
                            what: format!("{} {v} property {pname}", el.name),
                        });
                    }
                    let x = ty.read_le(&body[..n]);
                    body = &body[n..];
                    x
                };
            }
            if is_vertex {
                let p = [
                    vals[ix.unwrap_or(0)] as f32,
                    vals[iy.unwrap_or(0)] as f32,
                    vals[iz.unwrap_or(0)] as f32,
                ];
                if !p.iter().all(|c| c.is_finite()) {
                    return Err(FormatError::InvalidValue {
                        format: FMT,
                        what: format!("vertex {v} has a non-finite coordinate {p:?}"),
                    });
                }
                cloud.points.push(p);
                if let Some(l) = il {
                    cloud.labels.push(vals[l] as u8);
                }
            }
        }
    }
    if !elements.iter().any(|e| e.name == "vertex") {
        return Err(malformed("no `vertex` element"));
    }
    Ok(cloud)
}

fn find_header_end(bytes: &[u8]) -> Option<usize> {
    let pat = b"end_header";
    let pos = bytes.windows(pat.len()).position(|w| w == pat)?;
    let mut end = pos + pat.len();
    if bytes.get(end) == Some(&b'\r') {
        end += 1;
    }
    if bytes.get(end) == Some(&b'\n') {
        end += 1;
    }
    Some(end)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn binary_round_trip_with_labels() {
        let c =
            PointCloud { points: alloc::vec![[0.1, 0.2, 0.3], [-1.0, 2.5, 1e-7]], labels: alloc::vec![0, 3] };
        assert_eq!(read(&write(&c)).unwrap(), c);
    }

    #[test]
    fn reads_ascii_with_doubles_and_extra_properties() {
        let s = b"ply\nformat ascii 1.0\nelement vertex 2\nproperty double x\nproperty double y\nproperty double z\nproperty float nx\nend_header\n1 2 3 0\n4 5 6 1\n";
        let c = read(s).unwrap();
        assert_eq!(c.points, alloc::vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
        assert!(c.labels.is_empty());
    }

    #[test]
    fn errors_name_the_problem() {
        let trunc = b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n4 5\n";
        let e = read(trunc).unwrap_err().to_string();
        assert!(e.contains("vertex 1 property z"), "{e}");
        let nan = b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\nnan 0 0\n";
        assert!(read(nan).unwrap_err().to_string().contains("vertex 0"));
        let noz =
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n0 0\n";
        assert!(read(noz).unwrap_err().to_string().contains("x, y, z"));
        assert!(read(b"hello").is_err());
    }
}
