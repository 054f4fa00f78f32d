//! JSON written straight into a buffer for the messages of every recorded
//! state (`/scene`'s vehicles and links, `/vehicles`): most of a recording's
//! cost was serde formatting constant colours and sizes and escaping the
//! same keys ten times a second per session. The typed structs in
//! [`super::foxglove`] and [`super::VehiclesMessage`] stay the definition:
//! the constant parts are cut from their serde output once per recording,
//! and tests parse what is written here back into those types.

use serde::Serialize;

use super::foxglove::{Pose, Time, POSITION_DECIMALS, ROTATION_DECIMALS};
use crate::wire::{ForcesOut, V2};

/// Appends `s` as it is: for keys and punctuation known to need no escaping.
pub fn raw(out: &mut Vec<u8>, s: &str) {
    out.extend_from_slice(s.as_bytes());
}

pub fn uint(out: &mut Vec<u8>, n: u64) {
    out.extend_from_slice(itoa::Buffer::new().format(n).as_bytes());
}

/// A number exactly as serde_json writes it: shortest round trip, `null`
/// when not finite.
pub fn exact(out: &mut Vec<u8>, x: f64) {
    if x.is_finite() {
        out.extend_from_slice(zmij::Buffer::new().format_finite(x).as_bytes());
    } else {
        out.extend_from_slice(b"null");
    }
}

/// `x` rounded to `digits` decimals (at most 9), trailing zeros dropped:
/// the same number, written the same way, as serde_json writes
/// `(x * 10^digits).round() / 10^digits` (so `12.0`, not `12`), without the
/// float formatting. Not finite is written as 0.0; callers skip such
/// values where it matters.
// Inlined, so that with the callers' constant `digits` the divisions
// by powers of ten are multiplications.
#[inline(always)]
pub fn fixed(out: &mut Vec<u8>, x: f64, digits: u32) {
    let digits = digits.min(9);
    let scale = 10u64.pow(digits);
    let y = x * scale as f64;
    // Past 2^53 the rounding is meaningless anyway; the printed value is
    // then the float's own.
    if !(y.abs() < 9.007_199_254_740_992e15) {
        return exact(out, if x.is_finite() { x } else { 0.0 });
    }
    // `y.round()` (half away from zero) without libm's call: below 2^53
    // the truncation and what it left are exact.
    let t = y as i64;
    let left = y - t as f64;
    let n = t + (left >= 0.5) as i64 - (left <= -0.5) as i64;
    if n < 0 {
        out.push(b'-');
    }
    let n = n.unsigned_abs();
    let (whole, mut f) = (n / scale, n % scale);
    // The digits from the last: the fraction without its trailing zeros
    // (at least one digit), the point, the whole part.
    let mut buf = [0u8; 32];
    let mut at = buf.len();
    if f == 0 {
        at -= 1;
        buf[at] = b'0';
    } else {
        let mut width = digits;
        while f % 10 == 0 {
            f /= 10;
            width -= 1;
        }
        for _ in 0..width {
            at -= 1;
            buf[at] = b'0' + (f % 10) as u8;
            f /= 10;
        }
    }
    at -= 1;
    buf[at] = b'.';
    at = whole_digits(&mut buf, at, whole);
    out.extend_from_slice(&buf[at..]);
}

/// Writes `n` in decimal ending before `at`, two digits at a time; where
/// it starts.
fn whole_digits(buf: &mut [u8; 32], mut at: usize, mut n: u64) -> usize {
    while n >= 100 {
        let pair = (n % 100) as usize * 2;
        n /= 100;
        at -= 2;
        buf[at..at + 2].copy_from_slice(&PAIRS[pair..pair + 2]);
    }
    if n >= 10 {
        let pair = n as usize * 2;
        at -= 2;
        buf[at..at + 2].copy_from_slice(&PAIRS[pair..pair + 2]);
    } else {
        at -= 1;
        buf[at] = b'0' + n as u8;
    }
    at
}

/// "00" to "99".
const PAIRS: &[u8; 200] = b"0001020304050607080910111213141516171819\
2021222324252627282930313233343536373839\
4041424344454647484950515253545556575859\
6061626364656667686970717273747576777879\
8081828384858687888990919293949596979899";

/// `{"x":…,"y":…}`, each written by `number`.
pub fn v2_with(out: &mut Vec<u8>, p: V2, number: impl Fn(&mut Vec<u8>, f64)) {
    raw(out, "{\"x\":");
    number(out, p.x);
    raw(out, ",\"y\":");
    number(out, p.y);
    out.push(b'}');
}

/// One vehicle's force breakdown, as serde writes [`ForcesOut`], each
/// number written by `number` (exactly for our WebSocket, rounded for
/// the recordings).
pub fn forces_with(out: &mut Vec<u8>, f: &ForcesOut, number: impl Fn(&mut Vec<u8>, f64) + Copy) {
    for (i, (key, p)) in [
        ("leader", f.leader),
        ("neighbours", f.neighbours),
        ("obstacles", f.obstacles),
        ("obstacles_rotated", f.obstacles_rotated),
        ("vehicles", f.vehicles),
        ("damping", f.damping),
        ("control", f.control),
    ]
    .into_iter()
    .enumerate()
    {
        raw(out, if i == 0 { "{\"" } else { ",\"" });
        raw(out, key);
        raw(out, "\":");
        v2_with(out, p, number);
    }
    raw(out, ",\"force\":");
    number(out, f.force);
    raw(out, ",\"torque\":");
    number(out, f.torque);
    raw(out, ",\"obstacles_sensed\":");
    uint(out, f.obstacles_sensed.into());
    out.push(b'}');
}

/// `{"sec":…,"nsec":…}`
pub fn time(out: &mut Vec<u8>, t: Time) {
    raw(out, "{\"sec\":");
    uint(out, t.sec.into());
    raw(out, ",\"nsec\":");
    uint(out, t.nsec.into());
    out.push(b'}');
}

/// A pose on the ground plane, as [`Pose::planar`] makes it: position to
/// [`POSITION_DECIMALS`], the quaternion to [`ROTATION_DECIMALS`]. `z` is
/// given already written.
pub fn planar_pose(out: &mut Vec<u8>, x: f64, y: f64, z: &str, yaw: f64) {
    raw(out, "{\"position\":{\"x\":");
    fixed(out, x, POSITION_DECIMALS);
    raw(out, ",\"y\":");
    fixed(out, y, POSITION_DECIMALS);
    raw(out, ",\"z\":");
    raw(out, z);
    raw(out, "},\"orientation\":");
    yaw_quaternion(out, yaw);
    out.push(b'}');
}

/// The rotation by `yaw` about the vertical, as [`Pose::planar`] makes it:
/// `{"x":0.0,"y":0.0,"z":…,"w":…}` to 1e-6.
pub fn yaw_quaternion(out: &mut Vec<u8>, yaw: f64) {
    if yaw == 0.0 {
        return raw(out, "{\"x\":0.0,\"y\":0.0,\"z\":0.0,\"w\":1.0}");
    }
    let (s, c) = (yaw / 2.0).sin_cos();
    raw(out, "{\"x\":0.0,\"y\":0.0,\"z\":");
    fixed(out, s, ROTATION_DECIMALS);
    raw(out, ",\"w\":");
    fixed(out, c, ROTATION_DECIMALS);
    out.push(b'}');
}

/// What follows the pose in `primitive`'s JSON, cut from its serde output:
/// `,"size":…,"color":…}`. `primitive`'s first field must be `pose`, equal
/// to `pose`.
pub fn tail_after_pose<T: Serialize>(primitive: &T, pose: &Pose) -> String {
    let full = serde_json::to_string(primitive).expect("primitives serialise");
    let head = format!("{{\"pose\":{}", serde_json::to_string(pose).expect("poses serialise"));
    assert!(full.starts_with(&head), "{full} does not start with its pose");
    full[head.len()..].to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fixed_str(x: f64, digits: u32) -> String {
        let mut out = Vec::new();
        fixed(&mut out, x, digits);
        String::from_utf8(out).unwrap()
    }

    #[test]
    fn fixed_is_the_rounded_number() {
        let cases =
            [0.0, -0.0, 1.0, -1.0, 0.25, -40.46421, 12.00004, 12.00005, -0.00004, 1e-4, 123456.789012, 0.1, 7.0e9];
        for x in cases {
            for digits in [4, 6] {
                let s = fixed_str(x, digits);
                let p = 10f64.powi(digits as i32);
                let want = (x * p).round() / p;
                let got: f64 = s.parse().unwrap();
                assert_eq!(got, want, "{x} to {digits}: {s}");
                assert!(serde_json::from_str::<f64>(&s).is_ok(), "{s} is JSON");
            }
        }
        assert_eq!(fixed_str(-0.00004, 4), "0.0");
        assert_eq!(fixed_str(12.0, 4), "12.0");
        assert_eq!(fixed_str(0.0501, 4), "0.0501");
        assert_eq!(fixed_str(-2.5, 4), "-2.5");
        assert_eq!(fixed_str(f64::NAN, 4), "0.0");
        assert_eq!(fixed_str(1e300, 4), "1e+300");
    }

    #[test]
    fn fixed_matches_rounding_over_many_values() {
        let mut x = -1000.0;
        while x < 1000.0 {
            let s = fixed_str(x, 4);
            assert_eq!(s.parse::<f64>().unwrap(), (x * 1e4).round() / 1e4, "{x}");
            x += 0.123_456_7;
        }
    }

    #[test]
    fn exact_matches_serde() {
        for x in [0.0, -0.0, 1.0, 0.1, 1.0 / 3.0, -7.401486830834377e-17, 1e300, f64::NAN, f64::INFINITY] {
            let mut out = Vec::new();
            exact(&mut out, x);
            assert_eq!(String::from_utf8(out).unwrap(), serde_json::to_string(&x).unwrap());
        }
    }

    #[test]
    fn planar_pose_matches_the_typed_pose() {
        for (x, y, yaw) in [(1.0, -2.0, 0.0), (-40.4642, 0.75, 0.3), (3.0, 4.0, -3.1)] {
            let mut out = Vec::new();
            planar_pose(&mut out, x, y, "0.25", yaw);
            let got: serde_json::Value = serde_json::from_slice(&out).unwrap();
            assert_eq!(got, serde_json::to_value(Pose::planar(x, y, 0.25, yaw)).unwrap());
        }
    }
}
