//! TensorBoard scalars without TensorFlow: an event file is TFRecord
//! framing (length, masked CRC-32C, payload, masked CRC-32C) around
//! protobuf `Event` messages. Only the few fields a scalar needs are
//! written: `Event { wall_time = 1, step = 2, file_version = 3, summary = 5 }`,
//! `Summary { value = 1 }`, `Summary.Value { tag = 1, simple_value = 2 }`.

use std::io::Write;
use std::path::{Path, PathBuf};

/// CRC-32C (Castagnoli), the checksum TFRecord frames carry.
pub fn crc32c(bytes: &[u8]) -> u32 {
    const TABLE: [u32; 256] = {
        let mut t = [0u32; 256];
        let mut i = 0;
        while i < 256 {
            let mut c = i as u32;
            let mut k = 0;
            while k < 8 {
                c = if c & 1 != 0 {
                    0x82F6_3B78 ^ (c >> 1)
                } else {
                    c >> 1
                };
                k += 1;
            }
            t[i] = c;
            i += 1;
        }
        t
    };
    let mut c = !0u32;
    for &b in bytes {
        c = TABLE[((c ^ b as u32) & 0xff) as usize] ^ (c >> 8);
    }
    !c
}

fn masked(crc: u32) -> u32 {
    crc.rotate_right(15).wrapping_add(0xa282_ead8)
}

fn varint(mut v: u64, out: &mut Vec<u8>) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

fn field_bytes(field: u32, bytes: &[u8], out: &mut Vec<u8>) {
    varint(((field << 3) | 2) as u64, out);
    varint(bytes.len() as u64, out);
    out.extend_from_slice(bytes);
}

fn event(wall_time: f64, step: i64, body: impl FnOnce(&mut Vec<u8>)) -> Vec<u8> {
    let mut e = Vec::new();
    e.push(0x09); // wall_time, fixed64
    e.extend_from_slice(&wall_time.to_le_bytes());
    e.push(0x10); // step, varint
    varint(step as u64, &mut e);
    body(&mut e);
    e
}

/// The step of an event this writer wrote (wall_time, then step).
fn step_of(event: &[u8]) -> Option<i64> {
    if event.len() < 10 || event[0] != 0x09 || event[9] != 0x10 {
        return None;
    }
    let (mut v, mut shift) = (0u64, 0);
    for &b in &event[10..] {
        v |= ((b & 0x7f) as u64) << shift;
        if b & 0x80 == 0 {
            return Some(v as i64);
        }
        shift += 7;
        if shift >= 64 {
            return None;
        }
    }
    None
}

/// How many leading bytes of an event file are whole, checked records with
/// steps up to `max_step`.
fn kept_prefix(bytes: &[u8], max_step: i64) -> usize {
    let mut at = 0;
    while bytes.len() >= at + 12 {
        let len = u64::from_le_bytes(bytes[at..at + 8].try_into().expect("8 bytes")) as usize;
        let crc = u32::from_le_bytes(bytes[at + 8..at + 12].try_into().expect("4 bytes"));
        let end = at.saturating_add(12).saturating_add(len).saturating_add(4);
        if crc != masked(crc32c(&bytes[at..at + 8])) || end > bytes.len() {
            break;
        }
        let data = &bytes[at + 12..at + 12 + len];
        let data_crc = u32::from_le_bytes(bytes[end - 4..end].try_into().expect("4 bytes"));
        if data_crc != masked(crc32c(data)) || step_of(data).is_none_or(|s| s > max_step) {
            break;
        }
        at = end;
    }
    at
}

/// One run's event file.
pub struct EventWriter {
    file: std::io::BufWriter<std::fs::File>,
    pub path: PathBuf,
}

fn now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

impl EventWriter {
    /// Creates `events.out.tfevents.<seconds>.skyfleet` in `dir`.
    pub fn create(dir: &Path) -> std::io::Result<EventWriter> {
        let path = dir.join(format!("events.out.tfevents.{}.skyfleet", now() as u64));
        let mut w = EventWriter {
            file: std::io::BufWriter::new(std::fs::File::create(&path)?),
            path,
        };
        let first = event(now(), 0, |e| field_bytes(3, b"brain.Event:2", e));
        w.record(&first)?;
        w.file.flush()?;
        Ok(w)
    }

    /// Continues the event file in `dir` (a resumed run): its events past
    /// `max_step`, and any torn record at its end, are cut off, so the
    /// logged steps keep increasing. A new file when `dir` holds none.
    pub fn resume(dir: &Path, max_step: i64) -> std::io::Result<EventWriter> {
        let existing = std::fs::read_dir(dir)?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with("events.out.tfevents."))
            })
            .max();
        let Some(path) = existing else {
            return EventWriter::create(dir);
        };
        let bytes = std::fs::read(&path)?;
        let keep = kept_prefix(&bytes, max_step);
        let file = std::fs::OpenOptions::new().write(true).open(&path)?;
        file.set_len(keep as u64)?;
        let mut file = std::io::BufWriter::new(file);
        std::io::Seek::seek(&mut file, std::io::SeekFrom::End(0))?;
        Ok(EventWriter { file, path })
    }

    fn record(&mut self, data: &[u8]) -> std::io::Result<()> {
        let len = (data.len() as u64).to_le_bytes();
        self.file.write_all(&len)?;
        self.file.write_all(&masked(crc32c(&len)).to_le_bytes())?;
        self.file.write_all(data)?;
        self.file.write_all(&masked(crc32c(data)).to_le_bytes())
    }

    /// Scalars at one step, one event; flushed, so a live TensorBoard sees them.
    pub fn scalars(&mut self, step: i64, values: &[(&str, f64)]) -> std::io::Result<()> {
        let mut summary = Vec::new();
        for (tag, v) in values {
            let mut value = Vec::new();
            field_bytes(1, tag.as_bytes(), &mut value);
            value.push(0x15); // simple_value, fixed32
            value.extend_from_slice(&(*v as f32).to_le_bytes());
            field_bytes(1, &value, &mut summary);
        }
        let e = event(now(), step, |e| field_bytes(5, &summary, e));
        self.record(&e)?;
        self.file.flush()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_has_its_check_value() {
        // The standard check: CRC-32C("123456789") = 0xE3069283.
        assert_eq!(crc32c(b"123456789"), 0xE306_9283);
        assert_eq!(crc32c(b""), 0);
    }

    #[test]
    fn a_resumed_file_keeps_the_steps_up_to_the_checkpoint() {
        let dir = std::env::temp_dir().join(format!("skyfleet-tb-resume-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let mut w = EventWriter::create(&dir).unwrap();
        for step in [10, 20, 30, 40] {
            w.scalars(step, &[("a", step as f64)]).unwrap();
        }
        drop(w);
        let path = std::fs::read_dir(&dir)
            .unwrap()
            .next()
            .unwrap()
            .unwrap()
            .path();
        let whole = std::fs::read(&path).unwrap();
        // A torn record at the end (a kill mid-write) goes too.
        std::fs::write(&path, [&whole[..], &whole[whole.len() - 20..]].concat()).unwrap();
        let mut w = EventWriter::resume(&dir, 20).unwrap();
        w.scalars(30, &[("a", 31.0)]).unwrap();
        drop(w);
        let bytes = std::fs::read(&path).unwrap();
        let mut steps = Vec::new();
        let mut at = 0;
        while at < bytes.len() {
            let len = u64::from_le_bytes(bytes[at..at + 8].try_into().unwrap()) as usize;
            steps.push(step_of(&bytes[at + 12..at + 12 + len]).unwrap());
            at += 16 + len;
        }
        assert_eq!(steps, [0, 10, 20, 30]);
        assert_eq!(kept_prefix(&bytes, i64::MAX), bytes.len());
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_scalar_event_is_framed_and_encoded_by_hand() {
        let dir = std::env::temp_dir().join(format!("skyfleet-tb-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut w = EventWriter::create(&dir).unwrap();
        w.scalars(7, &[("a", 1.5)]).unwrap();
        let bytes = std::fs::read(&w.path).unwrap();
        // First record: the file version.
        let len = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        assert_eq!(
            u32::from_le_bytes(bytes[8..12].try_into().unwrap()),
            masked(crc32c(&bytes[..8]))
        );
        let first = &bytes[12..12 + len];
        assert!(first.windows(13).any(|x| x == b"brain.Event:2"));
        let rest = &bytes[12 + len + 4..];
        let len2 = u64::from_le_bytes(rest[..8].try_into().unwrap()) as usize;
        let e = &rest[12..12 + len2];
        // step 7, then summary { value { tag "a", simple_value 1.5 } }.
        assert_eq!(&e[9..11], &[0x10, 7]);
        let v = 1.5f32.to_le_bytes();
        assert_eq!(
            &e[11..],
            &[
                0x2a, 10, 0x0a, 8, 0x0a, 1, b'a', 0x15, v[0], v[1], v[2], v[3]
            ]
        );
        assert_eq!(
            u32::from_le_bytes(rest[12 + len2..16 + len2].try_into().unwrap()),
            masked(crc32c(e))
        );
        std::fs::remove_dir_all(&dir).ok();
    }
}
