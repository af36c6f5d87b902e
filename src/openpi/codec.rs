//! msgpack-numpy, the array encoding of openpi's `openpi_client.msgpack_numpy`.
//!
//! An array is a map `{__ndarray__: true, data: <bin>, dtype: "<f4", shape: [..]}` and a
//! numpy scalar is `{__npgeneric__: true, data: <value>, dtype: ".."}`. Python's packer
//! writes those four keys as msgpack bin (they are `bytes` in Python); other clients write
//! str, so decoding accepts both. Encoding writes bin keys, as openpi's unpacker looks them
//! up as `bytes` (`b"__ndarray__" in obj`).
//!
//! Invariants: decoding never panics on any input; every failure is a [`CodecError`] that
//! names the key path and what was wrong.

use rmpv::Value;

/// Why a frame could not be decoded.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{field}: {rule}")]
pub struct CodecError {
    pub field: String,
    pub rule: String,
}

pub(crate) fn err(field: impl Into<String>, rule: impl Into<String>) -> CodecError {
    CodecError {
        field: field.into(),
        rule: rule.into(),
    }
}

/// Element types an array may carry.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dtype {
    U8,
    I8,
    Bool,
    I32,
    I64,
    F32,
    F64,
}

impl Dtype {
    /// Parses a numpy dtype string (`|u1`, `<f4`, ...); big-endian is refused.
    pub fn parse(s: &str) -> Option<Dtype> {
        Some(match s {
            "|u1" | "<u1" | "=u1" | "u1" | "uint8" => Dtype::U8,
            "|i1" | "<i1" | "=i1" | "i1" | "int8" => Dtype::I8,
            "|b1" | "<b1" | "b1" | "bool" => Dtype::Bool,
            "<i4" | "i4" | "int32" => Dtype::I32,
            "<i8" | "i8" | "int64" => Dtype::I64,
            "<f4" | "f4" | "float32" => Dtype::F32,
            "<f8" | "f8" | "float64" => Dtype::F64,
            _ => return None,
        })
    }

    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            Dtype::U8 | Dtype::I8 | Dtype::Bool => 1,
            Dtype::I32 | Dtype::F32 => 4,
            Dtype::I64 | Dtype::F64 => 8,
        }
    }

    /// The numpy dtype string.
    pub fn as_str(self) -> &'static str {
        match self {
            Dtype::U8 => "|u1",
            Dtype::I8 => "|i1",
            Dtype::Bool => "|b1",
            Dtype::I32 => "<i4",
            Dtype::I64 => "<i8",
            Dtype::F32 => "<f4",
            Dtype::F64 => "<f8",
        }
    }
}

/// A decoded array: little-endian bytes of `shape.product()` elements of `dtype`.
#[derive(Debug, Clone, PartialEq)]
pub struct NdArray {
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    pub data: Vec<u8>,
}

impl NdArray {
    /// Number of elements.
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    /// True without elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The elements as f64 (exact for every supported dtype but large i64).
    pub fn to_f64(&self) -> Vec<f64> {
        let n = self.dtype.size();
        self.data
            .chunks_exact(n)
            .map(|b| match self.dtype {
                Dtype::U8 | Dtype::Bool => f64::from(b[0]),
                Dtype::I8 => f64::from(b[0] as i8),
                Dtype::I32 => f64::from(i32::from_le_bytes([b[0], b[1], b[2], b[3]])),
                Dtype::I64 => {
                    i64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]) as f64
                }
                Dtype::F32 => f64::from(f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
                Dtype::F64 => f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]),
            })
            .collect()
    }

    /// The elements as f32.
    pub fn to_f32(&self) -> Vec<f32> {
        self.to_f64().into_iter().map(|v| v as f32).collect()
    }
}

/// The text of a str or (UTF-8) bin value.
pub fn text(v: &Value) -> Option<&str> {
    match v {
        Value::String(s) => s.as_str(),
        Value::Binary(b) => std::str::from_utf8(b).ok(),
        _ => None,
    }
}

/// The value of `key` in a msgpack map, whether the key is str or bin.
pub fn get<'a>(map: &'a [(Value, Value)], key: &str) -> Option<&'a Value> {
    map.iter()
        .find(|(k, _)| text(k) == Some(key))
        .map(|(_, v)| v)
}

/// Decodes one msgpack value; trailing bytes are an error.
pub fn decode(bytes: &[u8]) -> Result<Value, CodecError> {
    let mut rest = bytes;
    let v = rmpv::decode::read_value(&mut rest)
        .map_err(|e| err("frame", format!("not valid msgpack: {e}")))?;
    if !rest.is_empty() {
        return Err(err(
            "frame",
            format!("{} bytes after the msgpack value", rest.len()),
        ));
    }
    Ok(v)
}

/// How much structure a frame may hold before it is built into a [`Value`] tree (see
/// [`check`]): the count of msgpack values (map keys included; a bin or str is one value,
/// its bytes count against the frame's byte limit) and the nesting of arrays and maps.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameLimits {
    pub max_elements: usize,
    pub max_depth: usize,
}

/// Walks the msgpack `bytes` marker by marker, without building anything, and refuses a
/// frame whose element count or nesting passes `limits` (or that is truncated). Cost:
/// one pass over the markers, at most `max_elements` of them, no allocation but a stack
/// of `max_depth` counters; a container whose header alone claims too many elements is
/// refused from the header. This runs before [`decode`], whose tree costs ~50 bytes per
/// element (a 16 MiB array of small ints would be ~1 GB).
///
/// The walk uses `rmp`'s marker table ([`rmp::Marker::from_u8`], the crate `rmpv` is
/// built on) and reads lengths from the slice by hand: `rmp::decode`'s readers would
/// copy each payload, and skipping `len` bytes of a slice is one bounds check.
pub fn check(bytes: &[u8], limits: FrameLimits) -> Result<(), CodecError> {
    use rmp::Marker;
    let truncated = || err("frame", "not valid msgpack: truncated");
    let mut pos = 0usize;
    // Values still to read in each open array or map.
    let mut open: Vec<u64> = Vec::with_capacity(limits.max_depth);
    let mut elements = 0usize;
    let too_many = |n: u64| {
        err(
            "frame",
            format!(
                "must hold at most {} msgpack elements (values and map keys; each number of a \
                 plain array counts one, so send arrays as msgpack-numpy), got at least {n}",
                limits.max_elements
            ),
        )
    };
    loop {
        let byte = *bytes.get(pos).ok_or_else(truncated)?;
        pos += 1;
        elements += 1;
        if elements > limits.max_elements {
            return Err(too_many(elements as u64));
        }
        let be = |pos: usize, n: usize| -> Result<u64, CodecError> {
            let b = bytes.get(pos..pos + n).ok_or_else(truncated)?;
            Ok(b.iter().fold(0u64, |acc, &x| (acc << 8) | u64::from(x)))
        };
        // (bytes to skip after the marker, children of a container)
        let (skip, children): (u64, u64) = match Marker::from_u8(byte) {
            Marker::FixPos(_) | Marker::FixNeg(_) => (0, 0),
            Marker::Null | Marker::True | Marker::False => (0, 0),
            Marker::Reserved => return Err(err("frame", "not valid msgpack: marker 0xc1")),
            Marker::U8 | Marker::I8 => (1, 0),
            Marker::U16 | Marker::I16 => (2, 0),
            Marker::U32 | Marker::I32 | Marker::F32 => (4, 0),
            Marker::U64 | Marker::I64 | Marker::F64 => (8, 0),
            Marker::FixStr(n) => (u64::from(n), 0),
            Marker::Str8 | Marker::Bin8 => (1 + be(pos, 1)?, 0),
            Marker::Str16 | Marker::Bin16 => (2 + be(pos, 2)?, 0),
            Marker::Str32 | Marker::Bin32 => (4 + be(pos, 4)?, 0),
            // An ext: its type byte and payload.
            Marker::FixExt1 => (2, 0),
            Marker::FixExt2 => (3, 0),
            Marker::FixExt4 => (5, 0),
            Marker::FixExt8 => (9, 0),
            Marker::FixExt16 => (17, 0),
            Marker::Ext8 => (2 + be(pos, 1)?, 0),
            Marker::Ext16 => (3 + be(pos, 2)?, 0),
            Marker::Ext32 => (5 + be(pos, 4)?, 0),
            Marker::FixArray(n) => (0, u64::from(n)),
            Marker::Array16 => (2, be(pos, 2)?),
            Marker::Array32 => (4, be(pos, 4)?),
            Marker::FixMap(n) => (0, 2 * u64::from(n)),
            Marker::Map16 => (2, 2 * be(pos, 2)?),
            Marker::Map32 => (4, 2 * be(pos, 4)?),
        };
        pos = usize::try_from(skip)
            .ok()
            .and_then(|s| pos.checked_add(s))
            .filter(|&p| p <= bytes.len())
            .ok_or_else(truncated)?;
        if children > 0 {
            let claimed = elements as u64 + children;
            if claimed > limits.max_elements as u64 {
                return Err(too_many(claimed));
            }
            if open.len() >= limits.max_depth {
                return Err(err(
                    "frame",
                    format!(
                        "must nest arrays and maps at most {} levels deep",
                        limits.max_depth
                    ),
                ));
            }
            open.push(children);
            continue;
        }
        // A value is complete: count it off its container, and every container it completes.
        loop {
            match open.last_mut() {
                None => {
                    return if pos == bytes.len() {
                        Ok(())
                    } else {
                        Err(err(
                            "frame",
                            format!("{} bytes after the msgpack value", bytes.len() - pos),
                        ))
                    };
                }
                Some(left) => {
                    *left -= 1;
                    if *left > 0 {
                        break;
                    }
                    open.pop();
                }
            }
        }
    }
}

/// Encodes one msgpack value.
pub fn encode(v: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    // Writing into a Vec cannot fail.
    let _ = rmpv::encode::write_value(&mut out, v);
    out
}

/// `v` as an array, if it is a msgpack-numpy `__ndarray__` map (else `Ok(None)`).
pub fn ndarray(field: &str, v: &Value) -> Result<Option<NdArray>, CodecError> {
    let Value::Map(map) = v else {
        return Ok(None);
    };
    if get(map, "__ndarray__").is_none() {
        return Ok(None);
    }
    let dtype_v = get(map, "dtype").ok_or_else(|| err(field, "__ndarray__ without dtype"))?;
    let dtype_s = text(dtype_v).ok_or_else(|| err(format!("{field}.dtype"), "must be a string"))?;
    let dtype = Dtype::parse(dtype_s).ok_or_else(|| {
        err(
            format!("{field}.dtype"),
            format!("unsupported dtype {dtype_s:?} (supported: |u1 <f4 <f8 <i4 <i8 |i1 |b1)"),
        )
    })?;
    let shape_v = get(map, "shape").ok_or_else(|| err(field, "__ndarray__ without shape"))?;
    let Value::Array(dims) = shape_v else {
        return Err(err(
            format!("{field}.shape"),
            "must be an array of integers",
        ));
    };
    let mut shape = Vec::with_capacity(dims.len());
    let mut count: usize = 1;
    for (i, d) in dims.iter().enumerate() {
        let d = d
            .as_u64()
            .and_then(|d| usize::try_from(d).ok())
            .ok_or_else(|| err(format!("{field}.shape[{i}]"), "must be an integer >= 0"))?;
        count = count
            .checked_mul(d)
            .ok_or_else(|| err(format!("{field}.shape"), "too many elements"))?;
        shape.push(d);
    }
    let data = match get(map, "data") {
        Some(Value::Binary(b)) => b,
        Some(_) => return Err(err(format!("{field}.data"), "must be bin")),
        None => return Err(err(field, "__ndarray__ without data")),
    };
    let want = count
        .checked_mul(dtype.size())
        .ok_or_else(|| err(format!("{field}.shape"), "too many elements"))?;
    if data.len() != want {
        return Err(err(
            format!("{field}.data"),
            format!(
                "must hold {count} elements of {} = {want} bytes for shape {shape:?}, got {}",
                dtype.as_str(),
                data.len()
            ),
        ));
    }
    Ok(Some(NdArray {
        dtype,
        shape,
        data: data.clone(),
    }))
}

/// The payload of a msgpack-numpy `__npgeneric__` map (else `None`).
pub fn npgeneric(v: &Value) -> Option<&Value> {
    match v {
        Value::Map(map) if get(map, "__npgeneric__").is_some() => get(map, "data"),
        _ => None,
    }
}

/// A number or a list of numbers: an array of any numeric dtype, a numpy scalar, a plain
/// msgpack number or an array of them.
pub fn numbers(field: &str, v: &Value) -> Result<Vec<f64>, CodecError> {
    if let Some(a) = ndarray(field, v)? {
        return Ok(a.to_f64());
    }
    if let Some(inner) = npgeneric(v) {
        return numbers(field, inner);
    }
    match v {
        Value::Array(items) => {
            let mut out = Vec::with_capacity(items.len());
            for (i, item) in items.iter().enumerate() {
                let f = format!("{field}[{i}]");
                match numbers(&f, item)?.as_slice() {
                    [x] => out.push(*x),
                    _ => return Err(err(f, "must be a number")),
                }
            }
            Ok(out)
        }
        Value::Boolean(b) => Ok(vec![f64::from(u8::from(*b))]),
        Value::Integer(_) | Value::F32(_) | Value::F64(_) => Ok(vec![number(v).unwrap_or(0.0)]),
        _ => Err(err(field, "must be a number or an array of numbers")),
    }
}

fn number(v: &Value) -> Option<f64> {
    match v {
        Value::Integer(i) => i.as_f64(),
        Value::F32(f) => Some(f64::from(*f)),
        Value::F64(f) => Some(*f),
        _ => None,
    }
}

/// A string: str, UTF-8 bin, or a numpy string scalar.
pub fn string(field: &str, v: &Value) -> Result<String, CodecError> {
    if let Some(inner) = npgeneric(v) {
        return string(field, inner);
    }
    text(v)
        .map(str::to_owned)
        .ok_or_else(|| err(field, "must be a string"))
}

/// A map key as openpi's packer writes it: bin.
fn bin_key(s: &str) -> Value {
    Value::Binary(s.as_bytes().to_vec())
}

/// `values` as a `<f4` msgpack-numpy array of `shape` (bin marker keys, bin data).
pub fn f32_array(shape: &[usize], values: &[f32]) -> Value {
    let mut data = Vec::with_capacity(values.len() * 4);
    for v in values {
        data.extend_from_slice(&v.to_le_bytes());
    }
    Value::Map(vec![
        (bin_key("__ndarray__"), Value::Boolean(true)),
        (bin_key("data"), Value::Binary(data)),
        (bin_key("dtype"), Value::from("<f4")),
        (
            bin_key("shape"),
            Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect()),
        ),
    ])
}

/// A msgpack map with str keys.
pub fn map(entries: Vec<(&str, Value)>) -> Value {
    Value::Map(
        entries
            .into_iter()
            .map(|(k, v)| (Value::from(k), v))
            .collect(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn key(s: &str, as_bin: bool) -> Value {
        if as_bin {
            Value::Binary(s.as_bytes().to_vec())
        } else {
            Value::from(s)
        }
    }

    fn array(dtype: &str, shape: &[u64], data: Vec<u8>, as_bin: bool) -> Value {
        Value::Map(vec![
            (key("__ndarray__", as_bin), Value::Boolean(true)),
            (key("data", as_bin), Value::Binary(data)),
            (key("dtype", as_bin), Value::from(dtype)),
            (
                key("shape", as_bin),
                Value::Array(shape.iter().map(|&d| Value::from(d)).collect()),
            ),
        ])
    }

    #[test]
    fn arrays_with_bin_and_str_marker_keys() {
        for as_bin in [true, false] {
            let v = decode(&encode(&array(
                "|u1",
                &[2, 3],
                vec![1, 2, 3, 4, 5, 6],
                as_bin,
            )))
            .unwrap();
            let a = ndarray("x", &v).unwrap().expect("an array");
            assert_eq!(a.dtype, Dtype::U8);
            assert_eq!(a.shape, vec![2, 3]);
            assert_eq!(a.data, vec![1, 2, 3, 4, 5, 6]);
            assert_eq!(a.len(), 6);
        }
    }

    #[test]
    fn dtypes_decode_to_their_values() {
        let f4: Vec<u8> = [1.5f32, -2.25]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let f8: Vec<u8> = [0.1f64, -3.0]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let i8s: Vec<u8> = [7i64, -9].iter().flat_map(|v| v.to_le_bytes()).collect();
        let i4: Vec<u8> = [70000i32, -1]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let cases = [
            ("|u1", vec![0u8, 255], vec![0.0, 255.0]),
            ("<u1", vec![3u8, 4], vec![3.0, 4.0]),
            ("<f4", f4, vec![1.5, -2.25]),
            ("<f8", f8, vec![0.1, -3.0]),
            ("<i8", i8s, vec![7.0, -9.0]),
            ("<i4", i4, vec![70000.0, -1.0]),
        ];
        for (dtype, data, want) in cases {
            let v = array(dtype, &[2], data, true);
            assert_eq!(numbers("x", &v).unwrap(), want, "{dtype}");
        }
    }

    #[test]
    fn shapes_are_checked_against_the_data() {
        let v = array("<f4", &[2, 2], vec![0; 12], true);
        let e = ndarray("obs", &v).unwrap_err();
        assert_eq!(e.field, "obs.data");
        assert!(e.rule.contains("16 bytes"), "{e}");
        // A 0-d array holds one element; an empty dim holds none.
        let v = array("<f8", &[], 2.0f64.to_le_bytes().to_vec(), true);
        assert_eq!(numbers("x", &v).unwrap(), vec![2.0]);
        let v = array("|u1", &[0, 3], vec![], false);
        assert!(ndarray("x", &v).unwrap().unwrap().is_empty());
    }

    #[test]
    fn npgeneric_scalars_and_plain_values() {
        for as_bin in [true, false] {
            let v = Value::Map(vec![
                (key("__npgeneric__", as_bin), Value::Boolean(true)),
                (key("data", as_bin), Value::F64(0.5)),
                (key("dtype", as_bin), Value::from("<f8")),
            ]);
            assert_eq!(numbers("x", &v).unwrap(), vec![0.5]);
            let s = Value::Map(vec![
                (key("__npgeneric__", as_bin), Value::Boolean(true)),
                (key("data", as_bin), Value::from("pick it")),
                (key("dtype", as_bin), Value::from("<U7")),
            ]);
            assert_eq!(string("p", &s).unwrap(), "pick it");
        }
        let list = Value::Array(vec![Value::from(1), Value::F32(2.5), Value::F64(-1.0)]);
        assert_eq!(numbers("x", &list).unwrap(), vec![1.0, 2.5, -1.0]);
        assert_eq!(
            string("p", &Value::Binary(b"hi".to_vec())).unwrap(),
            "hi".to_string()
        );
    }

    #[test]
    fn malformed_input_is_an_error_naming_the_field() {
        assert_eq!(decode(&[0x92, 0x01]).unwrap_err().field, "frame");
        assert_eq!(decode(&[]).unwrap_err().field, "frame");
        assert!(decode(&[0x01, 0x02]).unwrap_err().rule.contains("after"));
        // Truncated map.
        assert!(decode(&[0x82, 0xa1, b'a']).is_err());
        let bad_dtype = array(">f4", &[1], vec![0; 4], true);
        let e = ndarray("obs/x", &bad_dtype).unwrap_err();
        assert_eq!(e.field, "obs/x.dtype");
        let obj = array("|O", &[1], vec![0; 8], true);
        assert!(ndarray("x", &obj).is_err());
        let neg = array("|u1", &[1], vec![0], true);
        let Value::Map(mut m) = neg else { panic!() };
        m[3].1 = Value::Array(vec![Value::from(-1)]);
        assert_eq!(
            ndarray("x", &Value::Map(m)).unwrap_err().field,
            "x.shape[0]"
        );
        let Value::Map(mut m) = array("|u1", &[1], vec![0], true) else {
            panic!()
        };
        m[1].1 = Value::from("not bin");
        assert_eq!(ndarray("x", &Value::Map(m)).unwrap_err().field, "x.data");
        let huge = array("<f8", &[u64::MAX, 4], vec![], true);
        assert!(ndarray("x", &huge).is_err());
        assert!(numbers("x", &Value::from("s")).is_err());
        assert!(string("x", &Value::from(3)).is_err());
        assert!(numbers("x", &Value::Array(vec![Value::Array(vec![])])).is_err());
    }

    #[test]
    fn check_counts_elements_and_depth_before_building() {
        let limits = FrameLimits {
            max_elements: 20,
            max_depth: 3,
        };
        // A map with an ndarray and plain values passes, and a bin payload counts once.
        let ok = Value::Map(vec![
            (Value::from("a"), array("|u1", &[2, 3], vec![7; 6], true)),
            (
                Value::from("b"),
                Value::Array(vec![Value::from(1), Value::F64(2.0)]),
            ),
            (Value::from("c"), Value::Binary(vec![0; 70_000])),
        ]);
        // 19 elements: the map, 3 keys, the ndarray (map, 4 keys, 4 values, 2 dims),
        // the list (3), the bin.
        check(&encode(&ok), limits).unwrap();
        // Too many elements: refused from the array's header, naming the limit.
        let many = Value::Array((0..100).map(Value::from).collect());
        let e = check(&encode(&many), limits).unwrap_err();
        assert_eq!(e.field, "frame");
        assert!(e.rule.contains("at most 20 msgpack elements"), "{e}");
        assert!(e.rule.contains("at least 101"), "{e}");
        // A header claiming 2^32-1 elements over 5 bytes is refused the same way.
        let e = check(&[0xdd, 0xff, 0xff, 0xff, 0xff], limits).unwrap_err();
        assert!(e.rule.contains("at most 20"), "{e}");
        // Many small containers add up too (1 + 12 * 2 = 25).
        let flat = Value::Array(
            (0..12)
                .map(|_| Value::Array(vec![Value::from(1)]))
                .collect(),
        );
        assert!(check(&encode(&flat), limits)
            .unwrap_err()
            .rule
            .contains("at most 20"));
        // Depth: 3 levels pass, 4 do not.
        let nest = |d: usize| (0..d).fold(Value::from(1), |inner, _| Value::Array(vec![inner]));
        check(&encode(&nest(3)), limits).unwrap();
        let e = check(&encode(&nest(4)), limits).unwrap_err();
        assert!(e.rule.contains("at most 3 levels deep"), "{e}");
        // Empty containers, scalars, truncation and trailing bytes.
        check(&encode(&Value::Array(vec![])), limits).unwrap();
        check(&encode(&Value::from(3)), limits).unwrap();
        for bad in [
            &[][..],
            &[0x92, 0x01],
            &[0xc4, 0x05, 0x01],
            &[0xcb, 0, 0],
            &[0xc1],
        ] {
            assert!(check(bad, limits).is_err(), "{bad:?}");
        }
        assert!(check(&[0x01, 0x02], limits)
            .unwrap_err()
            .rule
            .contains("after"));
    }

    #[test]
    fn f32_arrays_encode_with_bin_keys_and_round_trip() {
        let v = f32_array(&[2, 2], &[1.0, 2.0, 3.0, -4.5]);
        let Value::Map(m) = &v else { panic!() };
        assert!(m.iter().all(|(k, _)| matches!(k, Value::Binary(_))));
        let back = decode(&encode(&v)).unwrap();
        let a = ndarray("a", &back).unwrap().unwrap();
        assert_eq!(a.dtype, Dtype::F32);
        assert_eq!(a.shape, vec![2, 2]);
        assert_eq!(a.to_f32(), vec![1.0, 2.0, 3.0, -4.5]);
    }
}
