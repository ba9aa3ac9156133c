//! Durable storage: an append-only episode log plus a small state file.
//!
//! # Format
//! `episodes.log`:
//! ```text
//! "TAPLOG01" <u32 LE header length> <header JSON> <u32 LE crc32 of the header JSON>
//! then per episode: <u32 LE frame length> <u32 LE crc32 of the frame> <Episode frame>
//! ```
//! The header carries the counters of the episodes that compaction has removed from the log, so
//! all-time counts survive compaction, and which numbered episodes of each actor process had
//! arrived, so that resends stay deduplicated across restarts. `state.json` holds the sampling counters.
//!
//! # Crash safety
//! Every episode is appended (and handed to the OS) before it becomes sampleable, so a killed
//! replay process loses nothing it stored; `fsync` runs at every checkpoint, so a power loss loses
//! at most one checkpoint period. A torn last record (a crash mid-append) fails its length or CRC
//! check and is cut off at start-up; a record whose CRC fails is damage, not a crash, and the
//! replay refuses to start rather than drop what follows it. Compaction and the state file are written to a temporary file,
//! synced and renamed over the old one, so a reader sees either the old or the new file, whole.
//! Frames are decoded and validated again on restore: a log from another protocol version is
//! refused rather than served.
//!
//! # Serving from the log
//! The log is also where the episodes are read from: the table in memory holds only an index
//! entry per episode, its [`Location`] (which file, which byte, how long), and sampling reads
//! the frames it does not find in the [`cache`](crate::cache) with positioned reads
//! (`pread`), which need no lock on the file and no seek shared with the writer. A record read
//! back is checked against its length and CRC again, so a disk that changed bytes under a
//! running replay is reported rather than served. Compaction writes a new file and hands back
//! where each kept record now lies; locations into the old file stay readable (an open file
//! outlives its rename) until the last one is dropped.

use crate::table::StoredEpisode;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fs::{self, File, OpenOptions};
use std::io::{self, BufReader, BufWriter, Read, Seek, SeekFrom, Write};
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use tap_proto::{decode, Episode, MAX_MESSAGE_BYTES};

const MAGIC: &[u8; 8] = b"TAPLOG01";
const LOG_FILE: &str = "episodes.log";
const STATE_FILE: &str = "state.json";

/// Per-actor all-time counters.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ActorCounts {
    /// Episodes inserted.
    pub episodes: u64,
    /// Transitions inserted.
    pub transitions: u64,
}

/// Counters of the episodes no longer in the log (compacted away).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LogHeader {
    /// Episodes inserted before the log's first record.
    pub base_episodes: u64,
    /// Transitions inserted before the log's first record.
    pub base_transitions: u64,
    /// Per-actor counts of those episodes.
    pub base_actors: BTreeMap<String, ActorCounts>,
    /// Which numbered episodes of each actor process had arrived when the header was written
    /// (the records after it add theirs at restore), so that a resend after a restart of the
    /// replay is still stored once.
    #[serde(default)]
    pub sequences: crate::sequences::Sequences,
}

/// Sampling counters, saved at each checkpoint.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ReplayState {
    /// Episodes ever sampled.
    pub episodes_sampled: u64,
    /// Sample batches served.
    pub sample_batches: u64,
    /// When this state was written (ms since the Unix epoch).
    pub saved_unix_ms: u64,
    /// The rate limiter's counters.
    #[serde(default)]
    pub limiter: Option<crate::rate_limiter::LimiterCounters>,
}

/// Storage errors, with the file they concern.
#[derive(Debug, thiserror::Error)]
pub enum StorageError {
    /// An I/O error.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The error.
        source: io::Error,
    },
    /// A file that is not what it should be.
    #[error("{path}: {message}")]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
}

fn io_err(path: &Path) -> impl FnOnce(io::Error) -> StorageError + '_ {
    move |source| StorageError::Io {
        path: path.to_owned(),
        source,
    }
}

/// One generation of the log file, open for positioned reads.
#[derive(Debug)]
pub struct LogFile {
    file: File,
    path: PathBuf,
}

impl LogFile {
    fn open(path: &Path) -> Result<Arc<Self>, StorageError> {
        let file = File::open(path).map_err(io_err(path))?;
        Ok(Arc::new(Self {
            file,
            path: path.to_owned(),
        }))
    }
}

/// Where one episode's record lies in the log.
#[derive(Clone, Debug)]
pub struct Location {
    file: Arc<LogFile>,
    /// First byte of the record (its length prefix).
    offset: u64,
    /// Bytes of the frame.
    len: u32,
}

impl Location {
    /// Bytes of the frame.
    pub fn frame_len(&self) -> usize {
        self.len as usize
    }

    /// First byte of the record in its file.
    pub fn offset(&self) -> u64 {
        self.offset
    }

    /// A location in no log (`/dev/null`), for the table's own tests.
    #[cfg(test)]
    pub(crate) fn unreadable() -> Self {
        Self {
            file: LogFile::open(Path::new("/dev/null")).expect("/dev/null opens"),
            offset: 0,
            len: 0,
        }
    }

    /// Reads the frame back, checking the record's length and CRC again.
    pub fn read(&self) -> Result<Vec<u8>, StorageError> {
        let LogFile { file, path } = &*self.file;
        let mut prefix = [0u8; 8];
        file.read_exact_at(&mut prefix, self.offset)
            .map_err(io_err(path))?;
        let mut frame = vec![0u8; self.len as usize];
        file.read_exact_at(&mut frame, self.offset + 8)
            .map_err(io_err(path))?;
        let (len, crc) = prefix.split_at(4);
        let intact = len == self.len.to_le_bytes()
            && crc == crc32fast::hash(&frame).to_le_bytes().as_slice();
        if !intact {
            return Err(StorageError::Corrupt {
                path: path.clone(),
                message: format!(
                    "the record at byte {} changed on disk after it was written (length or CRC \
                     mismatch)",
                    self.offset
                ),
            });
        }
        Ok(frame)
    }
}

/// What [`EpisodeLog::open`] found on disk.
pub struct Restored {
    /// The log header.
    pub header: LogHeader,
    /// The episodes in the log, oldest first, as index entries (their frames stay on disk).
    pub episodes: Vec<StoredEpisode>,
    /// The saved sampling counters (default if none were saved).
    pub state: ReplayState,
    /// Bytes cut off a torn last record.
    pub truncated_bytes: u64,
}

/// The open episode log.
pub struct EpisodeLog {
    dir: PathBuf,
    writer: BufWriter<File>,
    /// The current file, for the locations of the records appended to it.
    reader: Arc<LogFile>,
    bytes: u64,
    records: u64,
}

fn write_header(out: &mut impl Write, header: &LogHeader) -> io::Result<u64> {
    let json = serde_json::to_vec(header).map_err(io::Error::other)?;
    out.write_all(MAGIC)?;
    out.write_all(&(json.len() as u32).to_le_bytes())?;
    out.write_all(&json)?;
    out.write_all(&crc32fast::hash(&json).to_le_bytes())?;
    Ok((MAGIC.len() + 8 + json.len()) as u64)
}

fn write_record(out: &mut impl Write, frame: &[u8]) -> io::Result<u64> {
    out.write_all(&(frame.len() as u32).to_le_bytes())?;
    out.write_all(&crc32fast::hash(frame).to_le_bytes())?;
    out.write_all(frame)?;
    Ok(8 + frame.len() as u64)
}

/// Reads exactly `buf.len()` bytes; `Ok(false)` on a clean or torn end of file.
fn read_full(reader: &mut impl Read, buf: &mut [u8]) -> io::Result<bool> {
    match reader.read_exact(buf) {
        Ok(()) => Ok(true),
        Err(e) if e.kind() == io::ErrorKind::UnexpectedEof => Ok(false),
        Err(e) => Err(e),
    }
}

/// Writes `bytes` to `path` atomically: temporary file, fsync, rename, fsync of the folder.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> Result<(), StorageError> {
    let tmp = path.with_extension("tmp");
    {
        let mut f = File::create(&tmp).map_err(io_err(&tmp))?;
        f.write_all(bytes).map_err(io_err(&tmp))?;
        f.sync_all().map_err(io_err(&tmp))?;
    }
    fs::rename(&tmp, path).map_err(io_err(path))?;
    sync_dir(path)
}

fn sync_dir(path: &Path) -> Result<(), StorageError> {
    if let Some(dir) = path.parent() {
        File::open(dir)
            .and_then(|d| d.sync_all())
            .map_err(io_err(dir))?;
    }
    Ok(())
}

impl EpisodeLog {
    /// Opens (or creates) the log in `dir` and reads back everything it holds: each record is
    /// validated and indexed, one at a time, so memory holds one frame whatever the log's size.
    pub fn open(dir: &Path) -> Result<(Self, Restored), StorageError> {
        fs::create_dir_all(dir).map_err(io_err(dir))?;
        let path = dir.join(LOG_FILE);
        if !path.exists() {
            let mut bytes = Vec::new();
            write_header(&mut bytes, &LogHeader::default()).map_err(io_err(&path))?;
            write_atomically(&path, &bytes)?;
        }
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .open(&path)
            .map_err(io_err(&path))?;
        let file_len = file.metadata().map_err(io_err(&path))?.len();
        let corrupt = |message: String| StorageError::Corrupt {
            path: path.clone(),
            message,
        };
        let mut reader = BufReader::new(&file);
        let mut magic = [0u8; 8];
        let mut len = [0u8; 4];
        if !read_full(&mut reader, &mut magic).map_err(io_err(&path))? || &magic != MAGIC {
            return Err(corrupt("not a tap episode log (bad magic)".into()));
        }
        if !read_full(&mut reader, &mut len).map_err(io_err(&path))? {
            return Err(corrupt("truncated header".into()));
        }
        let header_len = u32::from_le_bytes(len) as usize;
        if header_len > 64 << 20 {
            return Err(corrupt(format!("header of {header_len} bytes")));
        }
        let mut json = vec![0u8; header_len];
        let mut crc = [0u8; 4];
        if !read_full(&mut reader, &mut json).map_err(io_err(&path))?
            || !read_full(&mut reader, &mut crc).map_err(io_err(&path))?
            || crc32fast::hash(&json) != u32::from_le_bytes(crc)
        {
            return Err(corrupt("damaged header".into()));
        }
        let header: LogHeader =
            serde_json::from_slice(&json).map_err(|e| corrupt(format!("header: {e}")))?;
        let mut good = (MAGIC.len() + 8 + header_len) as u64;
        let reader_file = LogFile::open(&path)?;
        let mut episodes = Vec::new();
        loop {
            let mut crc = [0u8; 4];
            if !read_full(&mut reader, &mut len).map_err(io_err(&path))?
                || !read_full(&mut reader, &mut crc).map_err(io_err(&path))?
            {
                break;
            }
            let frame_len = u32::from_le_bytes(len) as usize;
            if frame_len > MAX_MESSAGE_BYTES || good + 8 + frame_len as u64 > file_len {
                break;
            }
            let mut frame = vec![0u8; frame_len];
            if !read_full(&mut reader, &mut frame).map_err(io_err(&path))? {
                break;
            }
            // A crashed process leaves a short tail, never wrong bytes: a CRC mismatch is damage
            // of the file itself, and silently dropping every later record would lose data.
            if crc32fast::hash(&frame) != u32::from_le_bytes(crc) {
                return Err(corrupt(format!(
                    "damaged record at byte {good} (CRC mismatch); the {} records before it are \
                     intact: move the file away to start afresh, or keep a copy and truncate it \
                     to {good} bytes to keep them",
                    episodes.len()
                )));
            }
            let episode: Episode = decode(&frame, MAX_MESSAGE_BYTES)
                .map_err(|e| corrupt(format!("record at byte {good}: {e}")))?;
            let location = Location {
                file: reader_file.clone(),
                offset: good,
                len: frame_len as u32,
            };
            episodes.push(StoredEpisode::new(episode, location));
            good += 8 + frame_len as u64;
        }
        drop(reader);
        let truncated_bytes = file_len - good;
        if truncated_bytes > 0 {
            tracing::warn!(
                path = %path.display(), bytes = truncated_bytes,
                "cutting off a torn last record (the process stopped mid-append)"
            );
            file.set_len(good).map_err(io_err(&path))?;
            file.sync_all().map_err(io_err(&path))?;
        }
        let mut file = file;
        file.seek(SeekFrom::Start(good)).map_err(io_err(&path))?;
        let state_path = dir.join(STATE_FILE);
        let state = match fs::read(&state_path) {
            Ok(bytes) => serde_json::from_slice(&bytes).map_err(|e| StorageError::Corrupt {
                path: state_path.clone(),
                message: e.to_string(),
            })?,
            Err(e) if e.kind() == io::ErrorKind::NotFound => ReplayState::default(),
            Err(e) => return Err(io_err(&state_path)(e)),
        };
        let records = episodes.len() as u64;
        Ok((
            Self {
                dir: dir.to_owned(),
                writer: BufWriter::new(file),
                reader: reader_file,
                bytes: good,
                records,
            },
            Restored {
                header,
                episodes,
                state,
                truncated_bytes,
            },
        ))
    }

    fn path(&self) -> PathBuf {
        self.dir.join(LOG_FILE)
    }

    /// The folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Bytes in the log.
    pub fn bytes(&self) -> u64 {
        self.bytes
    }

    /// Records in the log.
    pub fn records(&self) -> u64 {
        self.records
    }

    /// Appends one validated episode frame and hands it to the OS (so that a positioned read
    /// finds it at once); returns where it lies. If that fails (a full disk), the log is cut back
    /// to its last whole record, so that the records appended once space returns follow it
    /// directly and a restart reads every one of them.
    pub fn append(&mut self, frame: &[u8]) -> Result<Location, StorageError> {
        let path = self.path();
        let written =
            write_record(&mut self.writer, frame).and_then(|n| self.writer.flush().map(|()| n));
        match written {
            Ok(n) => {
                let location = Location {
                    file: self.reader.clone(),
                    offset: self.bytes,
                    len: frame.len() as u32,
                };
                self.bytes += n;
                self.records += 1;
                Ok(location)
            }
            Err(e) => {
                if let Err(cut) = self.cut_back() {
                    tracing::error!("cutting the log back after a failed append: {cut}");
                }
                Err(io_err(&path)(e))
            }
        }
    }

    /// Drops what the writer still buffers and truncates the file to the last whole record.
    fn cut_back(&mut self) -> Result<(), StorageError> {
        let path = self.path();
        let file = self.writer.get_ref().try_clone().map_err(io_err(&path))?;
        // `into_parts` hands the unwritten bytes back instead of writing them.
        let (_, _unwritten) =
            std::mem::replace(&mut self.writer, BufWriter::new(file)).into_parts();
        let file = self.writer.get_mut();
        file.set_len(self.bytes).map_err(io_err(&path))?;
        file.seek(SeekFrom::Start(self.bytes))
            .map_err(io_err(&path))?;
        Ok(())
    }

    /// Makes everything appended so far durable and saves `state` (a checkpoint).
    pub fn checkpoint(&mut self, state: &ReplayState) -> Result<(), StorageError> {
        let path = self.path();
        self.writer.flush().map_err(io_err(&path))?;
        self.writer.get_ref().sync_data().map_err(io_err(&path))?;
        let json = serde_json::to_vec_pretty(state).map_err(|e| StorageError::Corrupt {
            path: self.dir.join(STATE_FILE),
            message: e.to_string(),
        })?;
        write_atomically(&self.dir.join(STATE_FILE), &json)
    }

    /// Rewrites the log to hold only `live` (the table's episodes, oldest first) under `header`
    /// (which must count everything dropped), replacing the old log atomically; returns where
    /// each kept record lies in the new file, in `live`'s order. The records are copied from the
    /// log itself (checked again as they are read), so compaction needs no frame in memory.
    pub fn compact<'a>(
        &mut self,
        header: &LogHeader,
        live: impl Iterator<Item = &'a Location>,
    ) -> Result<Vec<Location>, StorageError> {
        let path = self.path();
        let tmp = path.with_extension("compact");
        let mut bytes = 0;
        let mut kept = Vec::new();
        let written = (|| {
            let file = File::create(&tmp).map_err(io_err(&tmp))?;
            let mut out = BufWriter::new(file);
            bytes += write_header(&mut out, header).map_err(io_err(&tmp))?;
            for location in live {
                let frame = location.read()?;
                kept.push((bytes, location.len));
                bytes += write_record(&mut out, &frame).map_err(io_err(&tmp))?;
            }
            let file = out.into_inner().map_err(|e| io_err(&tmp)(e.into_error()))?;
            file.sync_all().map_err(io_err(&tmp))
        })();
        if let Err(e) = written {
            // A full disk: the old log stays as it was, and the partial copy gives its space back.
            let _ = fs::remove_file(&tmp);
            return Err(e);
        }
        fs::rename(&tmp, &path).map_err(io_err(&path))?;
        sync_dir(&path)?;
        let mut file = OpenOptions::new()
            .append(true)
            .open(&path)
            .map_err(io_err(&path))?;
        file.seek(SeekFrom::End(0)).map_err(io_err(&path))?;
        let reader = LogFile::open(&path)?;
        self.writer = BufWriter::new(file);
        self.reader = reader;
        self.bytes = bytes;
        self.records = kept.len() as u64;
        Ok(kept
            .into_iter()
            .map(|(offset, len)| Location {
                file: self.reader.clone(),
                offset,
                len,
            })
            .collect())
    }
}
