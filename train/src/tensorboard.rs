//! TensorBoard's event files, so a run can be followed with `tensorboard --logdir runs/`: the
//! scalars of `progress.csv` and `evaluations.csv` as `Event` records in an
//! `events.out.tfevents.*` file of the run folder.
//!
//! A record is TFRecord's framing: the length as u64 LE, its masked CRC-32C, the serialised
//! `Event`, the data's masked CRC-32C. The messages are the few fields of TensorFlow's
//! `event.proto` and `summary.proto` that scalars need, with their field numbers.

use std::collections::HashMap;
use std::fs::{self, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use anyhow::{Context, Result};
use prost::Message;

/// Names of event files start so (TensorBoard finds files by "tfevents" in the name).
const PREFIX: &str = "events.out.tfevents.";

#[derive(Clone, PartialEq, prost::Message)]
pub struct Event {
    #[prost(double, tag = "1")]
    pub wall_time: f64,
    #[prost(int64, tag = "2")]
    pub step: i64,
    #[prost(oneof = "What", tags = "3, 5")]
    pub what: Option<What>,
}

#[derive(Clone, PartialEq, prost::Oneof)]
pub enum What {
    /// The first record of every file: "brain.Event:2".
    #[prost(string, tag = "3")]
    FileVersion(String),
    #[prost(message, tag = "5")]
    Summary(Summary),
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct Summary {
    #[prost(message, repeated, tag = "1")]
    pub value: Vec<Value>,
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct Value {
    #[prost(string, tag = "1")]
    pub tag: String,
    #[prost(float, tag = "2")]
    pub simple_value: f32,
}

/// TFRecord's checksum: CRC-32C rotated and offset, so that a CRC of data holding CRCs is
/// not degenerate.
fn masked_crc(bytes: &[u8]) -> u32 {
    let crc = crc32c::crc32c(bytes);
    crc.rotate_right(15).wrapping_add(0xa282_ead8)
}

fn frame(event: &Event) -> Vec<u8> {
    let data = event.encode_to_vec();
    let len = (data.len() as u64).to_le_bytes();
    let mut out = Vec::with_capacity(data.len() + 16);
    out.extend_from_slice(&len);
    out.extend_from_slice(&masked_crc(&len).to_le_bytes());
    out.extend_from_slice(&data);
    out.extend_from_slice(&masked_crc(&data).to_le_bytes());
    out
}

/// The records of an events file up to the first one that is torn or fails its checksums
/// (what a crash mid-write leaves), and the byte length of those whole records.
pub fn read_records(bytes: &[u8]) -> (Vec<Event>, usize) {
    let mut events = Vec::new();
    let mut at = 0;
    while let Some(header) = bytes.get(at..at + 12) {
        let len_bytes: [u8; 8] = header[..8].try_into().unwrap();
        let len = u64::from_le_bytes(len_bytes) as usize;
        if masked_crc(&len_bytes) != u32::from_le_bytes(header[8..12].try_into().unwrap()) {
            break;
        }
        let Some(data) = bytes.get(at + 12..).and_then(|rest| rest.get(..len)) else {
            break;
        };
        let Some(crc) = bytes.get(at + 12 + len..at + 16 + len) else {
            break;
        };
        if masked_crc(data) != u32::from_le_bytes(crc.try_into().unwrap()) {
            break;
        }
        let Ok(event) = Event::decode(data) else {
            break;
        };
        events.push(event);
        at += 16 + len;
    }
    (events, at)
}

fn now() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

/// The events files of the run folder `dir`, sorted by name (none where `dir` does not
/// exist yet).
pub fn files(dir: &Path) -> Result<Vec<PathBuf>> {
    let entries = match fs::read_dir(dir) {
        Ok(entries) => entries,
        Err(err) if err.kind() == std::io::ErrorKind::NotFound => return Ok(vec![]),
        Err(err) => return Err(err).with_context(|| format!("listing {}", dir.display())),
    };
    let mut files: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                // A rewrite's copy left by an older build's crash is named so too.
                .is_some_and(|n| n.starts_with(PREFIX) && !n.ends_with(".tmp"))
        })
        .collect();
    files.sort();
    Ok(files)
}

/// The events file of the run folder `dir` (the newest by name where there are several).
fn find(dir: &Path) -> Result<Option<PathBuf>> {
    Ok(files(dir)?.pop())
}

/// Starts a new events file in `dir` with its file-version record.
pub fn create(dir: &Path) -> Result<PathBuf> {
    let path = dir.join(format!("{PREFIX}{}.ptn", now() as u64));
    let first = Event {
        wall_time: now(),
        step: 0,
        what: Some(What::FileVersion("brain.Event:2".into())),
    };
    fs::write(&path, frame(&first)).with_context(|| format!("writing {}", path.display()))?;
    Ok(path)
}

/// Where a rewrite writes the records before they replace the events file: named so that
/// neither [`files`] nor TensorBoard, which read every name holding "tfevents", take a copy
/// left by a crash for the run's events.
pub fn rewrite_file(dir: &Path) -> PathBuf {
    dir.join(".events-rewrite.tmp")
}

/// Writes the run's events file anew, holding `records` (step, scalars) in order: a resumed
/// run rebuilds it from its kept log rows, so the curves show neither the iterations lost to
/// the crash twice nor a gap where the old file was torn or damaged. Wall times are kept for
/// the steps whose old records are still readable.
pub fn rewrite(dir: &Path, records: &[(u64, Vec<(String, f64)>)]) -> Result<()> {
    let path = match find(dir)? {
        Some(path) => path,
        None => create(dir)?,
    };
    let bytes = fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
    let (old, _) = read_records(&bytes);
    let mut first = Event {
        wall_time: now(),
        step: 0,
        what: Some(What::FileVersion("brain.Event:2".into())),
    };
    // Each step's first readable summary gives its wall time.
    let mut wall_times = HashMap::new();
    for e in &old {
        match e.what {
            Some(What::Summary(_)) => {
                wall_times.entry(e.step).or_insert(e.wall_time);
            }
            Some(What::FileVersion(_)) => first.wall_time = e.wall_time,
            None => {}
        }
    }
    let mut out = frame(&first);
    for (step, scalars) in records {
        let wall_time = wall_times.get(&(*step as i64)).copied().unwrap_or_else(now);
        out.extend(frame(&summary(*step, wall_time, scalars)));
    }
    let tmp = rewrite_file(dir);
    fs::write(&tmp, out).with_context(|| format!("writing {}", tmp.display()))?;
    fs::rename(&tmp, &path)?;
    Ok(())
}

fn summary(step: u64, wall_time: f64, scalars: &[(String, f64)]) -> Event {
    Event {
        wall_time,
        step: step as i64,
        what: Some(What::Summary(Summary {
            value: scalars
                .iter()
                .map(|(tag, v)| Value {
                    tag: tag.clone(),
                    simple_value: *v as f32,
                })
                .collect(),
        })),
    }
}

/// Appends one record of scalars at `step` to the run's events file.
pub fn append_scalars(dir: &Path, step: u64, scalars: &[(String, f64)]) -> Result<()> {
    let path = match find(dir)? {
        Some(path) => path,
        None => create(dir)?,
    };
    let event = summary(step, now(), scalars);
    let mut file = OpenOptions::new()
        .append(true)
        .open(&path)
        .with_context(|| format!("opening {}", path.display()))?;
    file.write_all(&frame(&event))?;
    Ok(())
}

/// TensorBoard's group of a `progress.csv` column: `loss/` for what the update measured,
/// `train/` for the rest.
pub fn progress_tag(column: &str) -> String {
    let is_loss = ["policy_loss_", "value_loss_", "reward_loss_"]
        .iter()
        .any(|p| column.starts_with(p))
        || matches!(
            column,
            "loss" | "entropy" | "approx_kl" | "clip_fraction" | "explained_variance" | "grad_norm"
        );
    if is_loss {
        format!("loss/{column}")
    } else {
        format!("train/{column}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scalars(events: &[Event]) -> Vec<(i64, String, f32)> {
        events
            .iter()
            .filter_map(|e| match &e.what {
                Some(What::Summary(s)) => Some(
                    s.value
                        .iter()
                        .map(|v| (e.step, v.tag.clone(), v.simple_value))
                        .collect::<Vec<_>>(),
                ),
                _ => None,
            })
            .flatten()
            .collect()
    }

    #[test]
    fn the_checksum_is_tfrecords_masked_crc32c() {
        // CRC-32C's check value for "123456789" is 0xE3069283; masked as TFRecord does.
        assert_eq!(crc32c::crc32c(b"123456789"), 0xe306_9283);
        assert_eq!(
            masked_crc(b"123456789"),
            0xe306_9283u32.rotate_right(15).wrapping_add(0xa282_ead8)
        );
    }

    #[test]
    fn records_read_back_and_a_torn_tail_is_dropped() {
        let dir = tempfile::tempdir().unwrap();
        create(dir.path()).unwrap();
        append_scalars(dir.path(), 10, &[("train/sps".into(), 123.5)]).unwrap();
        append_scalars(dir.path(), 20, &[("train/sps".into(), 7.25)]).unwrap();
        let path = find(dir.path()).unwrap().unwrap();
        let bytes = fs::read(&path).unwrap();
        let (events, len) = read_records(&bytes);
        assert_eq!(len, bytes.len());
        assert_eq!(
            events[0].what,
            Some(What::FileVersion("brain.Event:2".into()))
        );
        assert_eq!(
            scalars(&events),
            vec![
                (10, "train/sps".into(), 123.5),
                (20, "train/sps".into(), 7.25)
            ]
        );
        // A crash mid-record, and a flipped bit: both end the readable records there.
        let (torn, _) = read_records(&bytes[..bytes.len() - 3]);
        assert_eq!(scalars(&torn).len(), 1);
        let mut flipped = bytes.clone();
        let last = flipped.len() - 6;
        flipped[last] ^= 1;
        assert_eq!(scalars(&read_records(&flipped).0).len(), 1);
    }

    #[test]
    fn a_rewrite_holds_the_given_records_and_keeps_readable_wall_times() {
        let dir = tempfile::tempdir().unwrap();
        create(dir.path()).unwrap();
        for step in [10, 20, 30] {
            append_scalars(dir.path(), step, &[("loss/loss".into(), step as f64)]).unwrap();
        }
        let path = find(dir.path()).unwrap().unwrap();
        let (before, _) = read_records(&fs::read(&path).unwrap());
        // Step 20's record damaged, and a torn tail.
        let mut bytes = fs::read(&path).unwrap();
        let second_end: usize = before[..3].iter().map(|e| 16 + e.encoded_len()).sum();
        bytes[second_end - 6] ^= 1;
        bytes.extend_from_slice(&[1, 2, 3]);
        fs::write(&path, bytes).unwrap();
        // A rewrite that crashed before its rename left its copy: it is neither listed as the
        // run's events nor in the way.
        fs::write(rewrite_file(dir.path()), b"half a copy").unwrap();
        let older = path.with_extension("tmp");
        fs::write(&older, b"an older build's half copy").unwrap();
        assert_eq!(files(dir.path()).unwrap(), std::slice::from_ref(&path));
        let records = [10, 20].map(|step| (step, vec![("loss/loss".into(), step as f64)]));
        rewrite(dir.path(), &records).unwrap();
        let mut left: Vec<_> = fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        left.sort();
        assert_eq!(
            left,
            [path.clone(), older],
            "the rewrite's copy became the events file"
        );
        append_scalars(dir.path(), 30, &[("loss/loss".into(), -1.0)]).unwrap();
        let bytes = fs::read(&path).unwrap();
        let (events, len) = read_records(&bytes);
        assert_eq!(len, bytes.len(), "nothing unreadable left");
        assert_eq!(
            scalars(&events),
            vec![
                (10, "loss/loss".into(), 10.0),
                (20, "loss/loss".into(), 20.0),
                (30, "loss/loss".into(), -1.0)
            ]
        );
        assert_eq!(events[0], before[0], "the file's version record kept");
        assert_eq!(
            events[1].wall_time, before[1].wall_time,
            "step 10's time kept"
        );
    }

    #[test]
    fn columns_are_grouped_as_training_or_loss() {
        assert_eq!(progress_tag("sps"), "train/sps");
        assert_eq!(progress_tag("recent_return"), "train/recent_return");
        assert_eq!(progress_tag("policy_loss_1"), "loss/policy_loss_1");
        assert_eq!(progress_tag("approx_kl"), "loss/approx_kl");
    }
}
