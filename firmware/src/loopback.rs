//! A loopback byte link: a fixed-capacity ring buffer whose reads return what was written.
//!
//! It stands in for the radio / V2X modem UART, which a board support crate supplies on real
//! hardware (any type implementing embedded-io's `Read + ReadReady + Write` plugs into
//! [`rsu_runtime::rsu::Rsu::run`] the same way). In this image the traffic scene writes vehicle
//! reports into it, the RSU reads them, and the RSU's own advisories loop back too: the RSU reads
//! those on its next tick and rejects them as echoes, which exercises the decoder's reject path.

use embedded_io::{ErrorKind, ErrorType, Read, ReadReady, Write};

/// A write did not fit: the ring was full. A UART would block instead; the loopback has no
/// reader on the other side to wait for, so it refuses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Full;

impl core::fmt::Display for Full {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str("loopback full")
    }
}

impl core::error::Error for Full {}

impl embedded_io::Error for Full {
    fn kind(&self) -> ErrorKind {
        ErrorKind::OutOfMemory
    }
}

/// A ring buffer of `C` bytes.
pub struct Loopback<const C: usize> {
    buf: [u8; C],
    /// Index of the oldest byte.
    head: usize,
    /// Bytes held.
    len: usize,
}

impl<const C: usize> Default for Loopback<C> {
    fn default() -> Self {
        Self::new()
    }
}

impl<const C: usize> Loopback<C> {
    const CAPACITY_OK: () = assert!(C > 0, "a loopback needs room for one byte");

    /// An empty ring. `const`, so a `static` of it lands in `.bss`.
    pub const fn new() -> Self {
        #[allow(clippy::let_unit_value)]
        let () = Self::CAPACITY_OK;
        Self { buf: [0; C], head: 0, len: 0 }
    }

    /// Free room, bytes.
    pub fn room(&self) -> usize {
        C - self.len
    }
}

impl<const C: usize> ErrorType for Loopback<C> {
    type Error = Full;
}

impl<const C: usize> Read for Loopback<C> {
    /// Copies out up to `buf.len()` of the oldest bytes; never blocks (returns 0 only when empty
    /// or `buf` is empty, so callers check [`ReadReady`] first, as the RSU does).
    fn read(&mut self, buf: &mut [u8]) -> Result<usize, Full> {
        let n = buf.len().min(self.len);
        // At most two contiguous runs: head..end of storage, then the wrapped part from 0.
        let first = n.min(C - self.head);
        buf[..first].copy_from_slice(&self.buf[self.head..self.head + first]);
        buf[first..n].copy_from_slice(&self.buf[..n - first]);
        self.head = (self.head + n) % C;
        self.len -= n;
        Ok(n)
    }
}

impl<const C: usize> ReadReady for Loopback<C> {
    fn read_ready(&mut self) -> Result<bool, Full> {
        Ok(self.len > 0)
    }
}

impl<const C: usize> Write for Loopback<C> {
    /// Appends as much of `buf` as fits; [`Full`] when not one byte does (`write` must not return
    /// `Ok(0)` for a non-empty buffer: `write_all` would panic on it).
    fn write(&mut self, buf: &[u8]) -> Result<usize, Full> {
        if buf.is_empty() {
            return Ok(0);
        }
        let n = buf.len().min(self.room());
        if n == 0 {
            return Err(Full);
        }
        let tail = (self.head + self.len) % C;
        let first = n.min(C - tail);
        self.buf[tail..tail + first].copy_from_slice(&buf[..first]);
        self.buf[..n - first].copy_from_slice(&buf[first..n]);
        self.len += n;
        Ok(n)
    }

    fn flush(&mut self) -> Result<(), Full> {
        Ok(())
    }
}
