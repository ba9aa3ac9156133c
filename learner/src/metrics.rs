//! Metrics a user can plot: a CSV file (one row per value: `wall_s,env_steps,updates,name,value`)
//! and TensorBoard event files (`events.out.tfevents.*`), both under the run folder.
//!
//! The event file format is TensorFlow's record format: per record a u64 length, its masked
//! CRC-32C, the bytes (an `Event` protobuf) and their masked CRC-32C. The protobuf is written by
//! hand: `Event{wall_time: 1 double, step: 2 int64, file_version: 3 string, summary: 5}` with
//! `Summary{value: 1 repeated Value{tag: 1 string, simple_value: 2 float}}`.

use std::fs::File;
use std::io::{self, BufWriter, Seek, Write};
use std::path::Path;
use std::time::{Instant, SystemTime, UNIX_EPOCH};

/// CRC-32C (Castagnoli), bitwise; records are small and few.
fn crc32c(bytes: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &b in bytes {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 != 0 {
                (crc >> 1) ^ 0x82f6_3b78
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

fn masked_crc(bytes: &[u8]) -> u32 {
    let c = crc32c(bytes);
    (c.rotate_right(15)).wrapping_add(0xa282_ead8)
}

fn varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

fn key(out: &mut Vec<u8>, field: u64, wire: u64) {
    varint(out, (field << 3) | wire);
}

fn length_delimited(out: &mut Vec<u8>, field: u64, bytes: &[u8]) {
    key(out, field, 2);
    varint(out, bytes.len() as u64);
    out.extend_from_slice(bytes);
}

/// Writes TensorBoard scalars.
pub struct EventWriter {
    out: BufWriter<File>,
}

impl EventWriter {
    /// A new event file in `dir`.
    pub fn create(dir: &Path) -> io::Result<Self> {
        std::fs::create_dir_all(dir)?;
        let now = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0);
        let host = std::fs::read_to_string("/etc/hostname").unwrap_or_else(|_| "host".into());
        let name = format!(
            "events.out.tfevents.{now}.{}.{}",
            host.trim(),
            std::process::id()
        );
        let mut w = Self {
            out: BufWriter::new(File::create(dir.join(name))?),
        };
        let mut event = Vec::new();
        Self::wall_time(&mut event);
        length_delimited(&mut event, 3, b"brain.Event:2");
        w.record(&event)?;
        Ok(w)
    }

    fn wall_time(event: &mut Vec<u8>) {
        let t = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map(|d| d.as_secs_f64())
            .unwrap_or(0.0);
        key(event, 1, 1);
        event.extend_from_slice(&t.to_le_bytes());
    }

    fn record(&mut self, data: &[u8]) -> io::Result<()> {
        let len = (data.len() as u64).to_le_bytes();
        self.out.write_all(&len)?;
        self.out.write_all(&masked_crc(&len).to_le_bytes())?;
        self.out.write_all(data)?;
        self.out.write_all(&masked_crc(data).to_le_bytes())
    }

    /// One scalar `tag` at `step`.
    pub fn scalar(&mut self, tag: &str, step: u64, value: f64) -> io::Result<()> {
        let mut v = Vec::new();
        length_delimited(&mut v, 1, tag.as_bytes());
        key(&mut v, 2, 5);
        v.extend_from_slice(&(value as f32).to_le_bytes());
        let mut summary = Vec::new();
        length_delimited(&mut summary, 1, &v);
        let mut event = Vec::new();
        Self::wall_time(&mut event);
        key(&mut event, 2, 0);
        varint(&mut event, step);
        length_delimited(&mut event, 5, &summary);
        self.record(&event)
    }

    /// Hands buffered records to the OS.
    pub fn flush(&mut self) -> io::Result<()> {
        self.out.flush()
    }
}

/// The CSV and TensorBoard writers of one run.
pub struct MetricsLog {
    csv: csv::Writer<File>,
    events: EventWriter,
    started: Instant,
    /// The wall time the run had logged before this process started (0 for a new run).
    wall_before: f64,
}

impl MetricsLog {
    /// Opens the run's `metrics.csv` (appending, so a resumed run continues it) and a new event
    /// file.
    /// A resumed run's `wall_s` goes on from the last row's, so its rows stay in time order
    /// and a plot against wall time shows the run's total training time.
    pub fn open(dir: &tap_proto::RunDir) -> io::Result<Self> {
        std::fs::create_dir_all(dir.root())?;
        let path = dir.metrics_csv();
        let mut file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)?;
        let wall_before = continue_csv(&mut file)?;
        file.seek(io::SeekFrom::End(0))?;
        let mut csv = csv::WriterBuilder::new()
            .has_headers(false)
            .from_writer(file);
        if wall_before.is_none() {
            csv.write_record(["wall_s", "env_steps", "updates", "name", "value"])?;
        }
        Ok(Self {
            csv,
            events: EventWriter::create(&dir.tensorboard())?,
            started: Instant::now(),
            wall_before: wall_before.unwrap_or(0.0),
        })
    }

    /// Writes one value (x axis: env steps).
    pub fn write(
        &mut self,
        env_steps: u64,
        updates: u64,
        name: &str,
        value: f64,
    ) -> io::Result<()> {
        let wall_s = self.wall_before + self.started.elapsed().as_secs_f64();
        self.csv.write_record([
            format!("{wall_s:.3}"),
            env_steps.to_string(),
            updates.to_string(),
            name.to_owned(),
            value.to_string(),
        ])?;
        self.events.scalar(name, env_steps, value)
    }

    /// Hands everything to the OS.
    pub fn flush(&mut self) -> io::Result<()> {
        self.csv.flush()?;
        self.events.flush()
    }
}

/// Readies an existing metrics.csv for appending and returns the wall time of its last complete
/// row (`Some(0.0)` when it has only the header), or `None` when it holds no complete line (a
/// new, empty file included).
/// A row cut short by a crash mid-write is removed, so the next row starts on a line of its own.
fn continue_csv(file: &mut File) -> io::Result<Option<f64>> {
    use std::io::{Read, SeekFrom};
    let len = file.metadata()?.len();
    // Rows are short: the last 64 KiB hold the last complete one (else the whole file is read).
    let mut from = len.saturating_sub(64 * 1024);
    let (tail, end) = loop {
        file.seek(SeekFrom::Start(from))?;
        let mut tail = Vec::new();
        file.read_to_end(&mut tail)?;
        match tail.iter().rposition(|&b| b == b'\n') {
            Some(end) => break (tail, end),
            None if from > 0 => from = 0,
            None => {
                // No newline at all: at most a partial header from a process that died at once.
                file.set_len(0)?;
                return Ok(None);
            }
        }
    };
    file.set_len(from + end as u64 + 1)?;
    let complete = &tail[..end];
    let last = match complete.iter().rposition(|&b| b == b'\n') {
        Some(i) => &complete[i + 1..],
        None => complete,
    };
    let wall = std::str::from_utf8(last)
        .ok()
        .and_then(|line| line.split(',').next())
        .and_then(|field| field.parse::<f64>().ok())
        .unwrap_or(0.0);
    Ok(Some(wall))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_known_value() {
        // The standard check value of CRC-32C.
        assert_eq!(crc32c(b"123456789"), 0xe306_9283);
    }

    #[test]
    fn writes_csv_and_readable_records() {
        let dir = tempfile::tempdir().unwrap();
        let mut log = MetricsLog::open(&tap_proto::RunDir::new(dir.path())).unwrap();
        log.write(100, 3, "losses/critic", 0.5).unwrap();
        log.flush().unwrap();
        let csv = std::fs::read_to_string(dir.path().join("metrics.csv")).unwrap();
        assert!(csv
            .lines()
            .nth(1)
            .unwrap()
            .ends_with(",100,3,losses/critic,0.5"));
        let tb = std::fs::read_dir(dir.path().join("tensorboard"))
            .unwrap()
            .next()
            .unwrap()
            .unwrap();
        let bytes = std::fs::read(tb.path()).unwrap();
        // Walk the records and check both CRCs of each.
        let mut at = 0;
        let mut records = 0;
        while at < bytes.len() {
            let len = u64::from_le_bytes(bytes[at..at + 8].try_into().unwrap()) as usize;
            let len_crc = u32::from_le_bytes(bytes[at + 8..at + 12].try_into().unwrap());
            assert_eq!(len_crc, masked_crc(&bytes[at..at + 8]));
            let data = &bytes[at + 12..at + 12 + len];
            let crc = u32::from_le_bytes(bytes[at + 12 + len..at + 16 + len].try_into().unwrap());
            assert_eq!(crc, masked_crc(data));
            at += 16 + len;
            records += 1;
        }
        assert_eq!(records, 2);
        assert!(bytes.windows(13).any(|w| w == b"losses/critic"));
    }

    #[test]
    fn a_resumed_log_continues_the_wall_clock_and_drops_a_cut_row() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("metrics.csv");
        // A run that logged until 120.5 s, then died in the middle of a row.
        std::fs::write(
            &path,
            "wall_s,env_steps,updates,name,value\n3.000,10,1,a,0.5\n120.500,900,80,a,0.25\n121.0,9",
        )
        .unwrap();
        let mut log = MetricsLog::open(&tap_proto::RunDir::new(dir.path())).unwrap();
        log.write(950, 81, "a", 0.125).unwrap();
        log.flush().unwrap();
        let csv = std::fs::read_to_string(&path).unwrap();
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(lines.len(), 4, "{csv}");
        assert_eq!(lines[2], "120.500,900,80,a,0.25");
        assert!(lines[3].ends_with(",950,81,a,0.125"), "{csv}");
        let wall: f64 = lines[3].split(',').next().unwrap().parse().unwrap();
        assert!((120.5..130.0).contains(&wall), "{wall}");
    }

    #[test]
    fn a_log_with_only_a_partial_header_starts_afresh() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("metrics.csv");
        std::fs::write(&path, "wall_s,env_st").unwrap();
        let mut log = MetricsLog::open(&tap_proto::RunDir::new(dir.path())).unwrap();
        log.write(1, 0, "a", 1.0).unwrap();
        log.flush().unwrap();
        let csv = std::fs::read_to_string(&path).unwrap();
        assert!(
            csv.starts_with("wall_s,env_steps,updates,name,value\n"),
            "{csv}"
        );
        assert_eq!(csv.lines().count(), 2, "{csv}");
    }
}
