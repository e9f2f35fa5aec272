//! A weights file: burn's record bytes, then a 24-byte trailer that proves
//! them whole (`skyfleet`, format 1, CRC-32 of the record, its length). A
//! truncated, damaged or foreign file is refused before burn's decoder sees
//! a byte of it, so nothing is ever loaded half way.

use std::path::Path;

const MAGIC: [u8; 8] = *b"skyfleet";
const FORMAT: u32 = 1;
/// Bytes of the trailer.
pub const TRAILER: usize = 24;

/// `record` with its trailer.
pub fn seal(record: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(record.len() + TRAILER);
    out.extend_from_slice(record);
    out.extend_from_slice(&MAGIC);
    out.extend_from_slice(&FORMAT.to_le_bytes());
    out.extend_from_slice(&crc32fast::hash(record).to_le_bytes());
    out.extend_from_slice(&(record.len() as u64).to_le_bytes());
    out
}

/// Whether `bytes` end in a skyfleet trailer (intact or not).
pub fn has_trailer(bytes: &[u8]) -> bool {
    bytes
        .len()
        .checked_sub(TRAILER)
        .is_some_and(|at| bytes[at..].starts_with(&MAGIC))
}

/// Why a file's bytes hold no whole record.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TrailerError {
    #[error("is {len} bytes, shorter than a skyfleet weights file's trailer")]
    Short { len: usize },
    #[error(
        "has no skyfleet trailer: truncated, or not written by skyfleet \
         (an older skyfleet's file: `skyfleet seal-weights FILE`)"
    )]
    NoTrailer,
    #[error("is of weights file format {found}, this build reads {FORMAT}")]
    Format { found: u32 },
    #[error("is damaged: its trailer says {said} bytes of weights, it holds {holds}")]
    Length { said: u64, holds: usize },
    #[error("is damaged: its checksum does not match its contents")]
    Checksum,
}

/// The record inside a sealed file's bytes, or why there is none.
pub fn open(bytes: &[u8]) -> Result<&[u8], TrailerError> {
    let Some(split) = bytes.len().checked_sub(TRAILER) else {
        return Err(TrailerError::Short { len: bytes.len() });
    };
    let (record, trailer) = bytes.split_at(split);
    if trailer[..8] != MAGIC {
        return Err(TrailerError::NoTrailer);
    }
    let word = |at: usize| u32::from_le_bytes(trailer[at..at + 4].try_into().expect("4 bytes"));
    if word(8) != FORMAT {
        return Err(TrailerError::Format { found: word(8) });
    }
    let length = u64::from_le_bytes(trailer[16..24].try_into().expect("8 bytes"));
    if length != record.len() as u64 {
        return Err(TrailerError::Length {
            said: length,
            holds: record.len(),
        });
    }
    if crc32fast::hash(record) != word(12) {
        return Err(TrailerError::Checksum);
    }
    Ok(record)
}

/// Writes `bytes` to `path` whole or not at all (aside, then renamed).
pub fn write(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let mut aside = path.as_os_str().to_owned();
    aside.push(".part");
    std::fs::write(&aside, bytes).and_then(|_| std::fs::rename(&aside, path))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sealed_record_opens_and_any_damage_is_refused() {
        let record: Vec<u8> = (0..1000u32).map(|i| (i * 7) as u8).collect();
        let sealed = seal(&record);
        assert_eq!(open(&sealed).unwrap(), &record[..]);
        for cut in [0, 1, 23, 24, 500, sealed.len() - 1] {
            assert!(open(&sealed[..cut]).is_err(), "cut at {cut}");
        }
        for at in [0, 499, 999, 1000, 1008, 1012, sealed.len() - 1] {
            let mut bad = sealed.clone();
            bad[at] ^= 0x10;
            assert!(open(&bad).is_err(), "flip at {at}");
        }
        assert_eq!(open(&record).unwrap_err(), TrailerError::NoTrailer);
        assert_eq!(
            open(&sealed[..23]).unwrap_err(),
            TrailerError::Short { len: 23 }
        );
    }
}
