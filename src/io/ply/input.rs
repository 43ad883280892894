//! A buffered byte source that knows its absolute offset, so every error can name the byte it hit.
//!
//! Own buffer instead of `BufReader` because the binary fast path decodes whole runs of records
//! straight out of it and needs to keep a partial record across refills.

use std::io::{self, Read};

const CAPACITY: usize = 256 * 1024;

pub(crate) struct Input<R> {
    inner: R,
    buf: Vec<u8>,
    start: usize,
    end: usize,
    /// Absolute offset of `buf[0]`.
    base: u64,
    eof: bool,
}

/// Where the next line lies in `Input::avail()`.
pub(crate) enum Line {
    /// `content` bytes of text (terminator excluded), `total` bytes to consume.
    Found {
        content: usize,
        total: usize,
    },
    Eof,
    TooLong,
}

impl<R: Read> Input<R> {
    pub fn new(inner: R) -> Self {
        Input {
            inner,
            buf: vec![0; CAPACITY],
            start: 0,
            end: 0,
            base: 0,
            eof: false,
        }
    }

    /// Absolute offset of the next unread byte.
    pub fn offset(&self) -> u64 {
        self.base + self.start as u64
    }

    pub fn avail(&self) -> &[u8] {
        &self.buf[self.start..self.end]
    }

    pub fn consume(&mut self, n: usize) {
        self.start = (self.start + n).min(self.end);
    }

    /// Buffers at least `min` bytes unless the input ends first; returns how many are buffered.
    /// The buffer only grows past its capacity when a caller really needs a longer run (a long
    /// line), and then only to what has actually arrived plus one step.
    pub fn fill(&mut self, min: usize) -> io::Result<usize> {
        if self.end - self.start >= min || self.eof {
            return Ok(self.end - self.start);
        }
        if self.start > 0 {
            self.buf.copy_within(self.start..self.end, 0);
            self.base += self.start as u64;
            self.end -= self.start;
            self.start = 0;
        }
        if self.buf.len() < min {
            let grown = min.max(self.buf.len().saturating_mul(2));
            self.buf.resize(grown, 0);
        }
        while self.end < min && !self.eof {
            match self.inner.read(&mut self.buf[self.end..]) {
                Ok(0) => self.eof = true,
                Ok(n) => self.end += n,
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) => return Err(e),
            }
        }
        Ok(self.end - self.start)
    }

    /// Discards up to `n` bytes; returns how many were discarded (fewer only at end of input).
    pub fn skip(&mut self, n: u64) -> io::Result<u64> {
        let mut left = n;
        while left > 0 {
            let have = self.fill(1)?;
            if have == 0 {
                break;
            }
            let k = (have as u64).min(left) as usize;
            self.consume(k);
            left -= k as u64;
        }
        Ok(n - left)
    }

    /// Finds the next `\n`-terminated line (the last line may lack the terminator).
    pub fn line(&mut self, max: usize) -> io::Result<Line> {
        let mut scanned = 0;
        loop {
            let avail = self.avail();
            if let Some(i) = avail[scanned..].iter().position(|&b| b == b'\n') {
                return Ok(Line::Found {
                    content: scanned + i,
                    total: scanned + i + 1,
                });
            }
            scanned = avail.len();
            if scanned > max {
                return Ok(Line::TooLong);
            }
            if self.eof {
                return Ok(if scanned == 0 {
                    Line::Eof
                } else {
                    Line::Found {
                        content: scanned,
                        total: scanned,
                    }
                });
            }
            self.fill(scanned + 1)?;
        }
    }
}
