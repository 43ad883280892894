//! Line-by-line reading of text headers (PLY, PCD) under a line and a header byte limit.
//!
//! Both formats count lines from 1 and name the line and its byte offset in every error; only the
//! wording differs, so each format passes its own in a [`Wording`].

use std::io::Read;

use super::FormatError;
use super::ply::input::{Input, Line};
use super::ply::{io_err, malformed};

/// A format's limits and the messages it gives when a header line cannot be read.
pub(crate) struct Wording {
    /// Longest header line accepted; real headers have short lines, garbage may have none.
    pub max_line: usize,
    /// Largest header accepted, so a stream of comment lines cannot run forever.
    pub max_header: u64,
    /// What ends the header (`end_header`, a DATA line), as the error's `expected`.
    pub end: &'static str,
    /// The header is over `max_header` bytes at this line.
    pub over_header: fn(line: u64) -> String,
    /// The input ends at this line and byte before the header does.
    pub ends_early: fn(line: u64, byte: u64) -> String,
    /// The line at this number and byte is over `max_line` bytes.
    pub too_long: fn(line: u64, byte: u64) -> String,
}

/// One header line, its terminator consumed.
pub(crate) struct HeaderLine {
    /// 1-based line number.
    pub no: u64,
    /// Byte offset of its first byte.
    pub start: u64,
    /// The bytes before the terminator.
    pub bytes: Vec<u8>,
    /// The input ended where the line did, without a newline.
    pub ends_input: bool,
}

impl HeaderLine {
    /// A malformed-header error pointing at this line.
    pub fn err(&self, message: String, expected: &str) -> FormatError {
        malformed(message, Some(self.no), Some(self.start), expected)
    }
}

/// Counts header lines as it reads them.
pub(crate) struct HeaderLines {
    wording: &'static Wording,
    read: u64,
}

impl HeaderLines {
    pub fn new(wording: &'static Wording) -> Self {
        HeaderLines { wording, read: 0 }
    }

    /// Lines read so far, including the last one.
    pub fn count(&self) -> u64 {
        self.read
    }

    /// Reads the next line, refusing it in the format's words when the header is over its limit,
    /// the input ends or the line is too long.
    pub fn next<R: Read>(&mut self, input: &mut Input<R>) -> Result<HeaderLine, FormatError> {
        let w = self.wording;
        let start = input.offset();
        self.read += 1;
        let no = self.read;
        let refuse = |msg: String, expected: &str| malformed(msg, Some(no), Some(start), expected);
        if start > w.max_header {
            return Err(refuse((w.over_header)(no), w.end));
        }
        let (content, total) = match input.line(w.max_line).map_err(io_err)? {
            Line::Found { content, total } => (content, total),
            Line::Eof => return Err(refuse((w.ends_early)(no, start), w.end)),
            Line::TooLong => return Err(refuse((w.too_long)(no, start), "a header line")),
        };
        let bytes = input.avail()[..content].to_vec();
        input.consume(total);
        Ok(HeaderLine {
            no,
            start,
            bytes,
            ends_input: content == total,
        })
    }
}

/// The first word of a header line and the words after it.
pub(crate) fn keyword_and_rest<'a>(
    mut words: impl Iterator<Item = &'a str>,
) -> (&'a str, Vec<&'a str>) {
    let keyword = words.next().unwrap_or("");
    (keyword, words.collect())
}
