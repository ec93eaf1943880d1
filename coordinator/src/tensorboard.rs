//! TensorBoard event files: every metric a task reports is also written as a scalar to
//! `<job run folder>/tensorboard/<task>/events.out.tfevents.<unix>.hdmi`, so `tensorboard
//! --logdir runs/` shows every job's curves.
//!
//! The format is TFRecord (length, masked CRC-32C of the length, data, masked CRC-32C of the
//! data) around `tensorflow.Event` protos, encoded by prost from the few messages and fields
//! TensorBoard's scalars read, declared here rather than generated from TensorFlow's protos.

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

/// `tensorflow.Event`, the fields TensorBoard's scalars read (tensorflow/core/util/event.proto).
#[derive(Clone, PartialEq, prost::Message)]
struct Event {
    /// Seconds since the epoch.
    #[prost(double, tag = "1")]
    wall_time: f64,
    /// The training step.
    #[prost(int64, tag = "2")]
    step: i64,
    /// A file-version header or a summary.
    #[prost(oneof = "EventBody", tags = "3, 5")]
    what: Option<EventBody>,
}

/// `Event.what`.
#[derive(Clone, PartialEq, prost::Oneof)]
enum EventBody {
    /// The file's first event: `brain.Event:2`.
    #[prost(string, tag = "3")]
    FileVersion(String),
    /// Scalars.
    #[prost(message, tag = "5")]
    Summary(Summary),
}

/// `tensorflow.Summary`.
#[derive(Clone, PartialEq, prost::Message)]
struct Summary {
    /// Its values.
    #[prost(message, repeated, tag = "1")]
    value: Vec<SummaryValue>,
}

/// `tensorflow.Summary.Value` with a `simple_value`.
#[derive(Clone, PartialEq, prost::Message)]
struct SummaryValue {
    /// The scalar's name.
    #[prost(string, tag = "1")]
    tag: String,
    /// `simple_value` (a oneof in TensorFlow's proto, so a 0 is written too).
    #[prost(oneof = "SummaryValueKind", tags = "2")]
    value: Option<SummaryValueKind>,
}

/// `Summary.Value.value`.
#[derive(Clone, PartialEq, prost::Oneof)]
enum SummaryValueKind {
    /// A float scalar.
    #[prost(float, tag = "2")]
    SimpleValue(f32),
}

/// One encoded `Event`: a file-version header, or a scalar.
fn event(wall_time: f64, step: i64, what: EventBody) -> Vec<u8> {
    prost::Message::encode_to_vec(&Event { wall_time, step, what: Some(what) })
}

/// A scalar's event body.
fn scalar(tag: &str, value: f32) -> EventBody {
    let value =
        SummaryValue { tag: tag.to_owned(), value: Some(SummaryValueKind::SimpleValue(value)) };
    EventBody::Summary(Summary { value: vec![value] })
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
                let version = EventBody::FileVersion("brain.Event:2".into());
                f.write_all(&record(&event(wall_time, 0, version)))?;
                v.insert(f)
            }
        };
        let data = event(wall_time, step as i64, scalar(tag, value as f32));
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
    fn a_scalar_event_is_the_protobuf_tensorflow_defines() {
        // Event{wall_time: 1.5, step: 3, summary{value{tag: "loss", simple_value: 0}}}, by hand:
        // field 1 fixed64, field 2 varint, field 5 length-delimited; the 0 is written (oneof).
        let mut want = vec![0x09];
        want.extend_from_slice(&1.5f64.to_le_bytes());
        want.extend_from_slice(&[0x10, 3, 0x2a, 13, 0x0a, 11, 0x0a, 4]);
        want.extend_from_slice(b"loss");
        want.push(0x15);
        want.extend_from_slice(&0f32.to_le_bytes());
        assert_eq!(event(1.5, 3, scalar("loss", 0.0)), want);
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
