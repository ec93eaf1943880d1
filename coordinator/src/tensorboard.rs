//! TensorBoard event files: every metric a task reports is also written as a scalar to
//! `<job run folder>/tensorboard/<task>/events.out.tfevents.<unix>.hdmi`, so `tensorboard
//! --logdir runs/` shows every job's curves.
//!
//! The format is TFRecord (length, masked CRC-32C of the length, data, masked CRC-32C of the
//! data) around `tensorflow.Event` protos, hand-encoded: `wall_time` (1, double), `step` (2,
//! int64), `file_version` (3, string) or `summary` (5) holding one `Summary.Value` with `tag`
//! (1) and `simple_value` (2, float).

use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;

/// CRC-32C (Castagnoli), bitwise.
pub fn crc32c(data: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &b in data {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 == 1 { (crc >> 1) ^ 0x82f6_3b78 } else { crc >> 1 };
        }
    }
    !crc
}

fn masked(crc: u32) -> u32 {
    crc.rotate_right(15).wrapping_add(0xa282_ead8)
}

fn varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

fn length_delimited(out: &mut Vec<u8>, tag: u8, bytes: &[u8]) {
    out.push(tag);
    varint(out, bytes.len() as u64);
    out.extend_from_slice(bytes);
}

/// One `Event` proto: a file-version header, or a scalar.
fn event(wall_time: f64, step: i64, body: EventBody<'_>) -> Vec<u8> {
    let mut e = vec![0x09];
    e.extend_from_slice(&wall_time.to_le_bytes());
    e.push(0x10);
    varint(&mut e, step as u64);
    match body {
        EventBody::Version => length_delimited(&mut e, 0x1a, b"brain.Event:2"),
        EventBody::Scalar { tag, value } => {
            let mut v = Vec::new();
            length_delimited(&mut v, 0x0a, tag.as_bytes());
            v.push(0x15);
            v.extend_from_slice(&value.to_le_bytes());
            let mut summary = Vec::new();
            length_delimited(&mut summary, 0x0a, &v);
            length_delimited(&mut e, 0x2a, &summary);
        }
    }
    e
}

enum EventBody<'a> {
    Version,
    Scalar { tag: &'a str, value: f32 },
}

/// A TFRecord framing of `data`.
fn record(data: &[u8]) -> Vec<u8> {
    let len = (data.len() as u64).to_le_bytes();
    let mut out = Vec::with_capacity(data.len() + 16);
    out.extend_from_slice(&len);
    out.extend_from_slice(&masked(crc32c(&len)).to_le_bytes());
    out.extend_from_slice(data);
    out.extend_from_slice(&masked(crc32c(data)).to_le_bytes());
    out
}

/// The task a scalar belongs to.
pub struct TaskRef<'a> {
    /// Its job's run folder.
    pub job_out: &'a Path,
    /// Its id.
    pub id: u64,
    /// Its name in the job.
    pub name: &'a str,
}

/// The open event files, one per task.
#[derive(Default)]
pub struct EventFiles {
    open: BTreeMap<u64, std::fs::File>,
}

impl EventFiles {
    /// Appends a scalar for `task`, creating its event file on first use. Errors are returned,
    /// not fatal.
    pub fn scalar(
        &mut self,
        task: TaskRef<'_>,
        tag: &str,
        step: u64,
        value: f64,
        wall_time: f64,
    ) -> std::io::Result<()> {
        let f = match self.open.entry(task.id) {
            std::collections::btree_map::Entry::Occupied(o) => o.into_mut(),
            std::collections::btree_map::Entry::Vacant(v) => {
                let dir = task.job_out.join("tensorboard").join(task.name);
                std::fs::create_dir_all(&dir)?;
                let name = format!("events.out.tfevents.{}.hdmi.{}", wall_time as u64, task.id);
                let mut f =
                    std::fs::OpenOptions::new().create(true).append(true).open(dir.join(name))?;
                f.write_all(&record(&event(wall_time, 0, EventBody::Version)))?;
                v.insert(f)
            }
        };
        let data = event(wall_time, step as i64, EventBody::Scalar { tag, value: value as f32 });
        f.write_all(&record(&data))
    }

    /// Closes a task's file (it ended).
    pub fn close(&mut self, task_id: u64) {
        self.open.remove(&task_id);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_matches_its_check_value() {
        // The CRC-32C catalogue's check value for "123456789".
        assert_eq!(crc32c(b"123456789"), 0xe306_9283);
        assert_eq!(crc32c(b""), 0);
    }

    #[test]
    fn records_frame_their_data_with_checksums() {
        let r = record(b"abc");
        assert_eq!(&r[..8], &3u64.to_le_bytes());
        assert_eq!(&r[8..12], &masked(crc32c(&3u64.to_le_bytes())).to_le_bytes());
        assert_eq!(&r[12..15], b"abc");
        assert_eq!(&r[15..], &masked(crc32c(b"abc")).to_le_bytes());
    }
}
