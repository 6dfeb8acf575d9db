//! An in-memory byte link: what the RSU loop reads from and writes to, without a radio.
//!
//! Benches, fuzz targets and host tests drive [`crate::rsu::Rsu::tick`] through it; fixed capacity
//! (heapless), so it also works on the target. Received bytes are queued with [`MemoryLink::receive`];
//! what the RSU wrote is in [`MemoryLink::sent`].

use heapless::{Deque, Vec};

/// A link whose incoming bytes come from a queue of `RX` bytes and whose outgoing bytes go to a buffer of `TX`.
#[derive(Default)]
pub struct MemoryLink<const RX: usize, const TX: usize> {
    rx: Deque<u8, RX>,
    tx: Vec<u8, TX>,
}

/// The link's only failure: a buffer is full.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LinkFull;

impl embedded_io::Error for LinkFull {
    fn kind(&self) -> embedded_io::ErrorKind {
        embedded_io::ErrorKind::OutOfMemory
    }
}

impl core::fmt::Display for LinkFull {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str("memory link buffer full")
    }
}

impl core::error::Error for LinkFull {}

impl<const RX: usize, const TX: usize> MemoryLink<RX, TX> {
    /// An empty link.
    pub fn new() -> Self {
        Self { rx: Deque::new(), tx: Vec::new() }
    }

    /// Queues `bytes` as received; fails, queuing nothing, when they do not fit.
    pub fn receive(&mut self, bytes: &[u8]) -> Result<(), LinkFull> {
        if self.rx.capacity() - self.rx.len() < bytes.len() {
            return Err(LinkFull);
        }
        for &b in bytes {
            let _ = self.rx.push_back(b); // room was checked above
        }
        Ok(())
    }

    /// Received bytes not yet read.
    pub fn pending(&self) -> usize {
        self.rx.len()
    }

    /// Everything written so far.
    pub fn sent(&self) -> &[u8] {
        &self.tx
    }

    /// Forgets what was written.
    pub fn clear_sent(&mut self) {
        self.tx.clear();
    }
}

impl<const RX: usize, const TX: usize> embedded_io::ErrorType for MemoryLink<RX, TX> {
    type Error = LinkFull;
}

impl<const RX: usize, const TX: usize> embedded_io::Read for MemoryLink<RX, TX> {
    fn read(&mut self, buf: &mut [u8]) -> Result<usize, Self::Error> {
        let mut n = 0;
        for slot in buf.iter_mut() {
            match self.rx.pop_front() {
                Some(b) => *slot = b,
                None => break,
            }
            n += 1;
        }
        Ok(n)
    }
}

impl<const RX: usize, const TX: usize> embedded_io::ReadReady for MemoryLink<RX, TX> {
    fn read_ready(&mut self) -> Result<bool, Self::Error> {
        Ok(!self.rx.is_empty())
    }
}

impl<const RX: usize, const TX: usize> embedded_io::Write for MemoryLink<RX, TX> {
    fn write(&mut self, buf: &[u8]) -> Result<usize, Self::Error> {
        if buf.is_empty() {
            return Ok(0);
        }
        let room = TX - self.tx.len();
        if room == 0 {
            return Err(LinkFull);
        }
        let n = room.min(buf.len());
        let _ = self.tx.extend_from_slice(&buf[..n]); // n fits by construction
        Ok(n)
    }

    fn flush(&mut self) -> Result<(), Self::Error> {
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use embedded_io::{Read, ReadReady, Write};

    #[test]
    fn bytes_go_through_in_order_and_overflow_is_refused() {
        let mut link: MemoryLink<4, 3> = MemoryLink::new();
        assert_eq!(link.receive(&[1, 2, 3]), Ok(()));
        assert_eq!(link.receive(&[4, 5]), Err(LinkFull));
        assert_eq!(link.pending(), 3);
        let mut buf = [0u8; 2];
        assert_eq!(link.read(&mut buf), Ok(2));
        assert_eq!(buf, [1, 2]);
        assert_eq!(link.read_ready(), Ok(true));
        assert_eq!(link.read(&mut buf), Ok(1));
        assert_eq!(link.read_ready(), Ok(false));
        assert_eq!(link.write(&[7, 8]), Ok(2));
        assert_eq!(link.write(&[9, 10]), Ok(1));
        assert_eq!(link.write(&[11]), Err(LinkFull));
        assert_eq!(link.sent(), &[7, 8, 9]);
        link.clear_sent();
        assert_eq!(link.sent(), &[] as &[u8]);
    }
}
