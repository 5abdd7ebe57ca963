//! Fixed-size message structs as bytes, for carriers that move bytes (the zenoh bridge).

/// A `#[repr(C)]` message whose every byte is a field (padding spelled out as `_pad` fields) and
/// whose fields are integers and floats only, so every bit pattern is a value.
///
/// # Safety
/// Implement only for types that hold exactly that.
pub unsafe trait Plain: Copy + 'static {
    fn as_bytes(&self) -> &[u8] {
        // SAFETY: the trait's contract: no uninitialised padding.
        unsafe { std::slice::from_raw_parts(self as *const Self as *const u8, std::mem::size_of::<Self>()) }
    }

    /// The value in `bytes`, when they are exactly its size (the receiver still validates it).
    fn from_bytes(bytes: &[u8]) -> Option<Self> {
        // SAFETY: any bit pattern is a value (the trait's contract); read_unaligned needs no alignment.
        (bytes.len() == std::mem::size_of::<Self>()).then(|| unsafe { std::ptr::read_unaligned(bytes.as_ptr() as *const Self) })
    }
}

// SAFETY: each is repr(C), u32/u64/f64 fields with explicit padding.
unsafe impl Plain for crate::control::Control {}
unsafe impl Plain for crate::control::Credits {}
unsafe impl Plain for crate::status::ProcessStatus {}
// SAFETY: repr(C), integers and floats, padding spelled out (`_pad`, `_pad2`), 8-byte multiple.
unsafe impl Plain for crate::stats::StatsReply {}
// SAFETY: repr(C): u32, u16, u16 (`_pad`), u64, u32, u32, u64; 32 bytes, no implicit padding.
unsafe impl Plain for crate::sample::SampleRequest {}

#[cfg(test)]
mod tests {
    use super::Plain;

    #[test]
    fn plain_messages_round_trip_and_wrong_sizes_are_refused() {
        let c = crate::control::Control::new(crate::control::Phase::Collect, 3, 7);
        assert_eq!(crate::control::Control::from_bytes(c.as_bytes()), Some(c));
        assert_eq!(crate::control::Control::from_bytes(&c.as_bytes()[1..]), None);
        let s = crate::status::ProcessStatus::new(crate::status::Role::Actor, 2);
        assert_eq!(crate::status::ProcessStatus::from_bytes(s.as_bytes()), Some(s));
    }
}
