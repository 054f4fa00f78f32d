//! The numbers a step computes with: one vehicle's `f64`, or four
//! vehicles' [`F4`], with the same operations lane by lane.

use std::ops::{Add, Div, Mul, Neg, Sub};

/// What the step's arithmetic needs of a number: `f64` for one vehicle,
/// [`F4`] for four, with the same operations lane by lane.
pub(crate) trait Lane:
    Copy
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
    + Add<f64, Output = Self>
    + Sub<f64, Output = Self>
    + Mul<f64, Output = Self>
    + Div<f64, Output = Self>
{
    type Mask: Copy;
    fn splat(v: f64) -> Self;
    fn abs(self) -> Self;
    fn sqrt(self) -> Self;
    fn lt(self, o: Self) -> Self::Mask;
    fn le(self, o: Self) -> Self::Mask;
    fn gt(self, o: Self) -> Self::Mask;
    fn eq(self, o: Self) -> Self::Mask;
    fn select(m: Self::Mask, a: Self, b: Self) -> Self;
    fn all<const K: usize>(m: [Self::Mask; K]) -> Self::Mask;
    fn any<const K: usize>(m: [Self::Mask; K]) -> Self::Mask;
    fn not(m: Self::Mask) -> Self::Mask;
    /// Whether every lane is set.
    fn every(m: Self::Mask) -> bool;
    /// Lanes where `v[i]` is not 0.
    fn load_mask(v: &[u8], i: usize) -> Self::Mask;
    /// The value (or values) at `v[i]`.
    fn load(v: &[f64], i: usize) -> Self;
    fn store(self, v: &mut [f64], i: usize);
    /// Writes the mask as 0 or 1 at `out[i]`; returns whether any is set.
    fn store_mask(m: Self::Mask, out: &mut [u8], i: usize) -> bool;
}

impl Lane for f64 {
    type Mask = bool;
    #[inline(always)]
    fn splat(v: f64) -> f64 {
        v
    }
    #[inline(always)]
    fn abs(self) -> f64 {
        f64::abs(self)
    }
    #[inline(always)]
    fn sqrt(self) -> f64 {
        f64::sqrt(self)
    }
    #[inline(always)]
    fn any<const K: usize>(m: [bool; K]) -> bool {
        m.iter().fold(false, |a, b| a | b)
    }
    #[inline(always)]
    fn load_mask(v: &[u8], i: usize) -> bool {
        v[i] != 0
    }
    #[inline(always)]
    fn lt(self, o: f64) -> bool {
        self < o
    }
    #[inline(always)]
    fn le(self, o: f64) -> bool {
        self <= o
    }
    #[inline(always)]
    fn gt(self, o: f64) -> bool {
        self > o
    }
    #[inline(always)]
    fn eq(self, o: f64) -> bool {
        self == o
    }
    #[inline(always)]
    fn select(m: bool, a: f64, b: f64) -> f64 {
        if m {
            a
        } else {
            b
        }
    }
    #[inline(always)]
    fn all<const K: usize>(m: [bool; K]) -> bool {
        m.iter().fold(true, |a, b| a & b)
    }
    #[inline(always)]
    fn not(m: bool) -> bool {
        !m
    }
    #[inline(always)]
    fn every(m: bool) -> bool {
        m
    }
    #[inline(always)]
    fn load(v: &[f64], i: usize) -> f64 {
        v[i]
    }
    #[inline(always)]
    fn store(self, v: &mut [f64], i: usize) {
        v[i] = self;
    }
    #[inline(always)]
    fn store_mask(m: bool, out: &mut [u8], i: usize) -> bool {
        out[i] = m as u8;
        m
    }
}

/// Four vehicles' values of one quantity. Each operation is a loop over the
/// four, which the compiler makes one SIMD instruction (two with SSE2).
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct F4(pub [f64; 4]);

/// Four lanes' outcomes of a comparison.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct M4(pub [bool; 4]);

macro_rules! lanewise {
    ($trait:ident, $f:ident, $op:tt) => {
        impl $trait for F4 {
            type Output = F4;
            #[inline(always)]
            fn $f(self, o: F4) -> F4 {
                F4(std::array::from_fn(|k| self.0[k] $op o.0[k]))
            }
        }
        impl $trait<f64> for F4 {
            type Output = F4;
            #[inline(always)]
            fn $f(self, o: f64) -> F4 {
                F4(std::array::from_fn(|k| self.0[k] $op o))
            }
        }
    };
}
lanewise!(Add, add, +);
lanewise!(Sub, sub, -);
lanewise!(Mul, mul, *);
lanewise!(Div, div, /);

impl Neg for F4 {
    type Output = F4;
    #[inline(always)]
    fn neg(self) -> F4 {
        F4(std::array::from_fn(|k| -self.0[k]))
    }
}

impl Lane for F4 {
    type Mask = M4;
    #[inline(always)]
    fn splat(v: f64) -> F4 {
        F4([v; 4])
    }
    #[inline(always)]
    fn abs(self) -> F4 {
        F4(std::array::from_fn(|k| self.0[k].abs()))
    }
    #[inline(always)]
    fn sqrt(self) -> F4 {
        F4(std::array::from_fn(|k| self.0[k].sqrt()))
    }
    #[inline(always)]
    fn any<const K: usize>(m: [M4; K]) -> M4 {
        M4(std::array::from_fn(|k| m.iter().fold(false, |a, b| a | b.0[k])))
    }
    #[inline(always)]
    fn load_mask(v: &[u8], i: usize) -> M4 {
        M4(std::array::from_fn(|k| v[i + k] != 0))
    }
    #[inline(always)]
    fn lt(self, o: F4) -> M4 {
        M4(std::array::from_fn(|k| self.0[k] < o.0[k]))
    }
    #[inline(always)]
    fn le(self, o: F4) -> M4 {
        M4(std::array::from_fn(|k| self.0[k] <= o.0[k]))
    }
    #[inline(always)]
    fn gt(self, o: F4) -> M4 {
        M4(std::array::from_fn(|k| self.0[k] > o.0[k]))
    }
    #[inline(always)]
    fn eq(self, o: F4) -> M4 {
        M4(std::array::from_fn(|k| self.0[k] == o.0[k]))
    }
    #[inline(always)]
    fn select(m: M4, a: F4, b: F4) -> F4 {
        F4(std::array::from_fn(|k| if m.0[k] { a.0[k] } else { b.0[k] }))
    }
    #[inline(always)]
    fn all<const K: usize>(m: [M4; K]) -> M4 {
        M4(std::array::from_fn(|k| m.iter().fold(true, |a, b| a & b.0[k])))
    }
    #[inline(always)]
    fn not(m: M4) -> M4 {
        M4(std::array::from_fn(|k| !m.0[k]))
    }
    #[inline(always)]
    fn every(m: M4) -> bool {
        m.0 == [true; 4]
    }
    #[inline(always)]
    fn load(v: &[f64], i: usize) -> F4 {
        F4(v[i..i + 4].try_into().expect("four lanes"))
    }
    #[inline(always)]
    fn store(self, v: &mut [f64], i: usize) {
        v[i..i + 4].copy_from_slice(&self.0);
    }
    #[inline(always)]
    fn store_mask(m: M4, out: &mut [u8], i: usize) -> bool {
        for (o, m) in out[i..i + 4].iter_mut().zip(m.0) {
            *o = m as u8;
        }
        m.0 != [false; 4]
    }
}
