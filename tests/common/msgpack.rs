//! openpi frames as openpi's own packer (`msgpack_numpy`) writes them: bin keys, numpy
//! arrays as `{__ndarray__, data, dtype, shape}` maps.

use rmpv::Value;

/// A msgpack bin holding `s` (how openpi's packer writes a numpy array's keys).
pub fn bin_key(s: &str) -> Value {
    Value::Binary(s.as_bytes().to_vec())
}

/// A msgpack-numpy array: `data` little-endian bytes of `dtype` (`|u1`, `<f4`) in `shape`.
pub fn nd(dtype: &str, shape: &[usize], data: Vec<u8>) -> Value {
    Value::Map(vec![
        (bin_key("__ndarray__"), Value::Boolean(true)),
        (bin_key("data"), Value::Binary(data)),
        (bin_key("dtype"), Value::from(dtype)),
        (
            bin_key("shape"),
            Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect()),
        ),
    ])
}
