//! Seeded mutations: structured (every field of a JSON or TOML file:
//! deleted, retyped, pushed to an edge value) and byte-level (truncated,
//! flipped, spliced; a PNG's header rewritten with a valid CRC so the
//! decoder, not the checksum, meets it).

/// A small seeded generator (xorshift64*), so a failing case is named by
/// its seed and index alone.
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64, index: u64) -> Self {
        let mut s = seed ^ index.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0xD1B5_4A32_D192_ED03;
        if s == 0 {
            s = 1;
        }
        let mut r = Self(s);
        for _ in 0..4 {
            r.next();
        }
        r
    }
    pub fn next(&mut self) -> u64 {
        let mut x = self.0;
        x ^= x >> 12;
        x ^= x << 25;
        x ^= x >> 27;
        self.0 = x;
        x.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    pub fn below(&mut self, n: usize) -> usize {
        if n == 0 {
            0
        } else {
            (self.next() % n as u64) as usize
        }
    }
    pub fn pick<'a, T>(&mut self, v: &'a [T]) -> &'a T {
        &v[self.below(v.len())]
    }
}

/// The values a field is replaced by: other types and edge values.
fn edge_json(r: &mut Rng, old: &serde_json::Value) -> serde_json::Value {
    use serde_json::{json, Value};
    let scaled = old.as_f64().map(|x| {
        // Mild changes (that still parse and pass the checks, and reach
        // the method) as well as edge values.
        let k = *r.pick(&[0.9, 1.1, 0.5, -1.0, 0.0, 1e-12, 10.0, 1e6, -1e6, 1e300]);
        json!(x * k)
    });
    let choices: Vec<Value> = vec![
        Value::Null,
        json!(true),
        json!("x"),
        json!(""),
        json!(0),
        json!(-1),
        json!(1e308),
        json!(-1e308),
        json!(5e-324),
        json!(u64::MAX),
        json!(i64::MIN),
        json!([]),
        json!({}),
        json!([[0, 0, 0]]),
        json!("../../../../etc/passwd"),
        json!("/dev/zero"),
        json!("a".repeat(70_000)),
        scaled.unwrap_or(Value::Null),
    ];
    r.pick(&choices).clone()
}

/// The fields of a JSON value, each named by its path (object keys and
/// array indices `#i`): every object member at any depth, and every element
/// of an array of arrays or objects. An array of scalars (a vector, a
/// keypoint, a matrix row) is one field; its elements are mutated through it.
pub fn json_fields(v: &serde_json::Value) -> Vec<Vec<String>> {
    fn walk(v: &serde_json::Value, here: &mut Vec<String>, out: &mut Vec<Vec<String>>) {
        match v {
            serde_json::Value::Object(m) => {
                for (k, c) in m {
                    here.push(k.clone());
                    out.push(here.clone());
                    walk(c, here, out);
                    here.pop();
                }
            }
            serde_json::Value::Array(a) if !a.iter().all(is_scalar) => {
                for (i, c) in a.iter().enumerate() {
                    here.push(format!("#{i}"));
                    out.push(here.clone());
                    walk(c, here, out);
                    here.pop();
                }
            }
            _ => {}
        }
    }
    let mut out = Vec::new();
    walk(v, &mut Vec::new(), &mut out);
    out
}

fn is_scalar(v: &serde_json::Value) -> bool {
    !(v.is_array() || v.is_object())
}

fn json_at<'a>(v: &'a mut serde_json::Value, path: &[String]) -> Option<&'a mut serde_json::Value> {
    let mut cur = v;
    for p in path {
        cur = match p.strip_prefix('#') {
            Some(i) => cur.get_mut(i.parse::<usize>().ok()?)?,
            None => cur.get_mut(p.as_str())?,
        };
    }
    Some(cur)
}

/// One structured mutation of the field at `path`: deleted, nested 2000
/// deep, replaced by another type or an edge value, or (an array of
/// scalars) one element replaced, or the array shortened or lengthened.
pub fn mutate_json_at(r: &mut Rng, v: &serde_json::Value, path: &[String]) -> (String, String) {
    let mut v = v.clone();
    let name = path.join(".");
    let op = r.below(10);
    let what = if op < 2 {
        let (last, parent) = path.split_last().expect("non-empty path");
        match (
            json_at(&mut v, parent).expect("parent"),
            last.strip_prefix('#'),
        ) {
            (serde_json::Value::Array(a), Some(i)) => {
                a.remove(i.parse::<usize>().expect("index"));
            }
            (serde_json::Value::Object(m), None) => {
                m.remove(last);
            }
            _ => {}
        }
        format!("deleted {name}")
    } else if op < 3 {
        let mut deep = serde_json::json!(0);
        for _ in 0..2000 {
            deep = serde_json::Value::Array(vec![deep]);
        }
        *json_at(&mut v, path).expect("path") = deep;
        format!("nested {name} 2000 deep")
    } else {
        let slot = json_at(&mut v, path).expect("path");
        match slot {
            serde_json::Value::Array(a) if !a.is_empty() && a.iter().all(is_scalar) && op < 8 => {
                if op < 6 {
                    let i = r.below(a.len());
                    let new = edge_json(r, &a[i]);
                    let w = format!("{name}.#{i} = {}", short(&new.to_string()));
                    a[i] = new;
                    w
                } else if op < 7 {
                    a.pop();
                    format!("{name} shortened to {}", a.len())
                } else {
                    let extra = a[0].clone();
                    a.push(extra);
                    format!("{name} lengthened to {}", a.len())
                }
            }
            _ => {
                let new = edge_json(r, slot);
                let w = format!("{name} = {}", short(&new.to_string()));
                *slot = new;
                w
            }
        }
    };
    (v.to_string(), what)
}

fn short(s: &str) -> String {
    if s.len() > 40 {
        format!(
            "{}… ({} bytes)",
            s.chars().take(40).collect::<String>(),
            s.len()
        )
    } else {
        s.to_owned()
    }
}

/// The keys of a TOML table, each named by its path: every key at any
/// depth, inside tables and arrays of tables (`#i`).
pub fn toml_fields(t: &toml::Table) -> Vec<Vec<String>> {
    fn walk(t: &toml::Table, here: &mut Vec<String>, out: &mut Vec<Vec<String>>) {
        for (k, c) in t {
            here.push(k.clone());
            out.push(here.clone());
            match c {
                toml::Value::Table(tt) => walk(tt, here, out),
                toml::Value::Array(a) => {
                    for (i, e) in a.iter().enumerate() {
                        if let toml::Value::Table(tt) = e {
                            here.push(format!("#{i}"));
                            walk(tt, here, out);
                            here.pop();
                        }
                    }
                }
                _ => {}
            }
            here.pop();
        }
    }
    let mut out = Vec::new();
    walk(t, &mut Vec::new(), &mut out);
    out
}

fn toml_table_at<'a>(t: &'a mut toml::Table, path: &[String]) -> Option<&'a mut toml::Table> {
    let mut cur = t;
    let mut i = 0;
    while i < path.len() {
        let v = cur.get_mut(&path[i])?;
        cur = match (v, path.get(i + 1).and_then(|p| p.strip_prefix('#'))) {
            (toml::Value::Array(a), Some(k)) => {
                i += 1;
                a.get_mut(k.parse::<usize>().ok()?)?.as_table_mut()?
            }
            (v, _) => v.as_table_mut()?,
        };
        i += 1;
    }
    Some(cur)
}

/// One structured mutation of the key at `path`: deleted, retyped or set to
/// an edge value, or an unknown key added beside it.
pub fn mutate_toml_at(r: &mut Rng, t: &toml::Table, path: &[String]) -> (String, String) {
    let mut v = t.clone();
    let (last, parent) = path.split_last().expect("non-empty path");
    let name = path.join(".");
    let table = toml_table_at(&mut v, parent).expect("parent table");
    let op = r.below(10);
    let what = if op == 0 {
        table.remove(last);
        format!("deleted {name}")
    } else if op == 1 {
        table.insert(format!("{last}_unknown"), toml::Value::Integer(1));
        format!("added {name}_unknown")
    } else {
        let old = table.get(last).cloned();
        let scaled = match &old {
            Some(toml::Value::Float(x)) => Some(toml::Value::Float(
                x * *r.pick(&[0.9, 1.1, -1.0, 0.0, 1e-9, 1e9]),
            )),
            Some(toml::Value::Integer(x)) => Some(toml::Value::Integer(
                x.saturating_mul(*r.pick(&[-1, 0, 1_000_000])),
            )),
            Some(toml::Value::Array(a)) if !a.is_empty() => {
                let mut a = a.clone();
                let i = r.below(a.len());
                a[i] = toml::Value::Float(f64::NAN);
                Some(toml::Value::Array(a))
            }
            _ => None,
        };
        let mut choices = vec![
            toml::Value::String("yes".into()),
            toml::Value::String(String::new()),
            toml::Value::String("/dev/zero".into()),
            toml::Value::Boolean(true),
            toml::Value::Integer(0),
            toml::Value::Integer(-1),
            toml::Value::Integer(i64::MAX),
            toml::Value::Float(f64::NAN),
            toml::Value::Float(f64::INFINITY),
            toml::Value::Float(-1e300),
            toml::Value::Float(1e-300),
            toml::Value::Float(1e12),
            toml::Value::Array(vec![]),
            toml::Value::Array(vec![toml::Value::Float(f64::NAN); 3]),
            toml::Value::Table(toml::Table::new()),
        ];
        if let Some(s) = scaled {
            // Scaled values are the likeliest to parse and reach a check.
            choices.extend(std::iter::repeat_n(s, 6));
        }
        let new = r.pick(&choices).clone();
        let w = format!("{name} = {new}");
        table.insert(last.clone(), new);
        w
    };
    (toml::to_string(&v).unwrap_or_default(), what)
}

/// One byte-level mutation; `None` means "empty the file".
pub fn mutate_bytes(r: &mut Rng, b: &[u8]) -> Option<(Vec<u8>, String)> {
    if b.is_empty() {
        return None;
    }
    let mut out = b.to_vec();
    let what = match r.below(6) {
        0 => {
            let n = r.below(b.len());
            out.truncate(n);
            format!("truncated to {n} of {} bytes", b.len())
        }
        1 => {
            let k = 1 + r.below(16);
            for _ in 0..k {
                let i = r.below(out.len());
                out[i] ^= 1 << r.below(8);
            }
            format!("{k} bits flipped")
        }
        2 => {
            // Flip inside the first 64 bytes: headers.
            let i = r.below(out.len().min(64));
            out[i] = r.next() as u8;
            format!("header byte {i} set")
        }
        3 => {
            let i = r.below(out.len());
            let n = 1 + r.below(4096);
            let junk: Vec<u8> = (0..n).map(|_| r.next() as u8).collect();
            out.splice(i..i, junk);
            format!("{n} random bytes inserted at {i}")
        }
        4 => return None,
        _ => {
            let n = 1 + r.below(8192);
            out = (0..n).map(|_| r.next() as u8).collect();
            format!("replaced by {n} random bytes")
        }
    };
    Some((out, what))
}

fn crc32(bytes: &[u8]) -> u32 {
    let mut c = !0u32;
    for &b in bytes {
        c ^= u32::from(b);
        for _ in 0..8 {
            c = if c & 1 != 0 {
                0xEDB8_8320 ^ (c >> 1)
            } else {
                c >> 1
            };
        }
    }
    !c
}

/// A PNG with its IHDR width/height/bit depth/colour type rewritten and the
/// CRC made valid again (so the header check, not the checksum, must
/// refuse it).
pub fn mutate_png_header(r: &mut Rng, b: &[u8]) -> Option<(Vec<u8>, String)> {
    if b.len() < 33 || &b[12..16] != b"IHDR" {
        return None;
    }
    let mut out = b.to_vec();
    let (field, at, val): (&str, usize, Vec<u8>) = match r.below(4) {
        0 => (
            "width",
            16,
            (*r.pick(&[0u32, 1, 639, 641, 65_535, u32::MAX]))
                .to_be_bytes()
                .to_vec(),
        ),
        1 => (
            "height",
            20,
            (*r.pick(&[0u32, 1, 479, 481, 1 << 20, u32::MAX]))
                .to_be_bytes()
                .to_vec(),
        ),
        2 => ("bit depth", 24, vec![*r.pick(&[1u8, 2, 4, 8, 16, 3, 255])]),
        _ => ("colour type", 25, vec![*r.pick(&[0u8, 2, 3, 4, 6, 7, 255])]),
    };
    out[at..at + val.len()].copy_from_slice(&val);
    let crc = crc32(&out[12..29]);
    out[29..33].copy_from_slice(&crc.to_be_bytes());
    Some((out, format!("PNG {field} set to {val:?} (CRC fixed)")))
}
