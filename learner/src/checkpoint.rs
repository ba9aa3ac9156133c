//! The learner's checkpoint on disk: the agent's tensors and the counters beside them
//! (`checkpoint/agent.ot`, `checkpoint/progress.json`), and the newest weights version broadcast
//! (`checkpoint/published_version`). Every file is replaced through a temporary one and a rename,
//! so a failed or interrupted write leaves the previous checkpoint loadable, and the tensors
//! carry their own CRC32, so a damaged file is refused rather than loaded.

use crate::agent::{Agent, AgentConfig};
use crate::process::{LearnerError, Result};
use std::path::{Path, PathBuf};
use tap_net::nn::network::NetworkSpec;
use tap_proto::RunDir;
use tch::{Device, Tensor};

/// Counters saved beside the agent's tensors.
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct Progress {
    /// Env steps the replay had received.
    pub env_steps: u64,
    /// The newest weights version made.
    pub weights_version: u64,
}

/// The newest version broadcast before (0 if none is recorded). The newest weights version a
/// run has broadcast is kept beside the checkpoint: a learner that resumes from a checkpoint
/// older than its last broadcast goes on above it, since actors ignore versions no newer than
/// what they hold and an on-policy replay would hand the restarted learner the dead one's
/// episodes as its own.
pub fn read_published_version(dir: &RunDir) -> Result<u64> {
    let path = dir.published_version();
    match std::fs::read_to_string(&path) {
        Ok(text) => text
            .trim()
            .parse()
            .map_err(|_| LearnerError::file("reading", &path, "not a version")),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(0),
        Err(e) => Err(LearnerError::file("reading", &path, e)),
    }
}

/// Records `version` before it goes out, so a killed learner leaves the old number or the new
/// one. (No fsync per broadcast: it guards against the process dying, not the machine.)
pub fn write_published_version(dir: &RunDir, version: u64) -> Result<()> {
    let folder = dir.checkpoint();
    std::fs::create_dir_all(&folder).map_err(|e| LearnerError::file("creating", &folder, e))?;
    replace_file(
        &dir.published_version(),
        format!("{version}\n").as_bytes(),
        false,
    )
}

/// `path` with `.tmp` appended: where a new version of the file is written before it replaces
/// the old one.
fn temporary(path: &Path) -> PathBuf {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    PathBuf::from(tmp)
}

/// Writes `bytes` to `path` through a temporary file beside it and a rename, so a reader (or a
/// restart after a crash) sees the old file or the new one, whole; `durable` syncs the
/// temporary file first, so a power loss cannot leave the new name empty.
fn replace_file(path: &Path, bytes: &[u8], durable: bool) -> Result<()> {
    let tmp = temporary(path);
    write_temporary(&tmp, bytes, durable)
        .and_then(|()| std::fs::rename(&tmp, path))
        .map_err(|e| LearnerError::file("writing", path, e))
}

/// Writes (and with `durable`, syncs) a temporary file; on failure (a full disk) it is removed,
/// giving its space back.
fn write_temporary(tmp: &Path, bytes: &[u8], durable: bool) -> std::io::Result<()> {
    let written = std::fs::write(tmp, bytes).and_then(|()| match durable {
        true => std::fs::File::open(tmp).and_then(|f| f.sync_all()),
        false => Ok(()),
    });
    if written.is_err() {
        let _ = std::fs::remove_file(tmp);
    }
    written
}

/// A `Write` into memory that the caller keeps a handle on (libtorch's stream writer wants to
/// own its stream).
#[derive(Clone, Default)]
struct SharedBuffer(std::sync::Arc<std::sync::Mutex<Vec<u8>>>);

impl std::io::Write for SharedBuffer {
    fn write(&mut self, bytes: &[u8]) -> std::io::Result<usize> {
        let mut buf = self.0.lock().unwrap_or_else(|p| p.into_inner());
        buf.extend_from_slice(bytes);
        Ok(bytes.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

/// The agent's tensors in libtorch's format (what `Tensor::load_multi` reads), in memory.
///
/// Serialised to memory and written by [`write_temporary`], not by `Tensor::save_multi`: on a
/// full disk, libtorch's file writer throws from a destructor and aborts the whole process
/// (measured with the temporary file a link to `/dev/full`), where the disk's error should only
/// fail this checkpoint.
fn serialise(agent: &Agent) -> std::result::Result<Vec<u8>, String> {
    let mut state: Vec<(String, Tensor)> = agent.state();
    let crc = checksum(&state)?;
    state.push((CHECKSUM.into(), Tensor::from_slice(&[i64::from(crc)])));
    let buffer = SharedBuffer::default();
    Tensor::save_multi_to_stream(&state, buffer.clone()).map_err(|e| e.to_string())?;
    let bytes = std::mem::take(&mut *buffer.0.lock().unwrap_or_else(|p| p.into_inner()));
    Ok(bytes)
}

/// The checkpoint entry holding the CRC32 of every other entry (name, kind, shape and bytes, in
/// name order). libtorch's reader does not check its zip's CRCs: of 200 truncated copies of a SAC
/// agent's checkpoint and 1,000 with one byte overwritten, 205 were refused and 251 loaded other
/// weights without an error.
/// Kept inside the same file, the checksum cannot be paired with other tensors by a crash
/// between renames.
const CHECKSUM: &str = "checkpoint.crc32";

/// The CRC32 of `state`'s entries (the agent's, without [`CHECKSUM`]).
fn checksum(state: &[(String, Tensor)]) -> std::result::Result<u32, String> {
    let mut entries: Vec<&(String, Tensor)> = state.iter().collect();
    entries.sort_by(|a, b| a.0.cmp(&b.0));
    let mut hasher = crc32fast::Hasher::new();
    for (name, tensor) in entries {
        let tensor = tch::no_grad(|| tensor.to_device(Device::Cpu).contiguous());
        hasher.update(name.as_bytes());
        hasher.update(format!("{:?} {:?}", tensor.kind(), tensor.size()).as_bytes());
        let numel = tensor.numel();
        let mut bytes = vec![0u8; numel * tensor.kind().elt_size_in_bytes()];
        tensor
            .f_copy_data_u8(&mut bytes, numel)
            .map_err(|e| format!("{name}: {e}"))?;
        hasher.update(&bytes);
    }
    Ok(hasher.finalize())
}

/// Checks a loaded checkpoint against its [`CHECKSUM`] entry and removes the entry. A
/// checkpoint without one is loaded unverified, with a warning.
fn verify(path: &Path, state: &mut Vec<(String, Tensor)>) -> std::result::Result<(), String> {
    let Some(at) = state.iter().position(|(name, _)| name == CHECKSUM) else {
        tracing::warn!(path = %path.display(), "the checkpoint has no checksum; loaded unverified");
        return Ok(());
    };
    let (_, entry) = state.swap_remove(at);
    let recorded = entry
        .f_int64_value(&[0])
        .map_err(|e| format!("damaged: its checksum entry is unreadable ({e})"))?;
    let computed = checksum(state)?;
    if recorded != i64::from(computed) {
        return Err(format!(
            "damaged: its tensors' CRC32 is {computed:08x}, the checkpoint recorded {recorded:08x}"
        ));
    }
    Ok(())
}

/// Writes the agent and the counters. Both are written and synced under temporary names before
/// either replaces its file, so a write that fails (a full disk, an I/O error) leaves the
/// previous checkpoint whole and loadable and the learner running; only a crash between the two
/// renames could pair new parameters with the previous counters.
pub fn save_checkpoint(dir: &RunDir, agent: &Agent, progress: &Progress) -> Result<()> {
    let folder = dir.checkpoint();
    std::fs::create_dir_all(&folder).map_err(|e| LearnerError::file("creating", &folder, e))?;
    let tmp = dir.checkpoint_tensors_partial();
    let tensors = serialise(agent).map_err(|e| LearnerError::file("saving", &tmp, e))?;
    write_temporary(&tmp, &tensors, true).map_err(|e| LearnerError::file("saving", &tmp, e))?;
    let counters = serde_json::to_vec_pretty(progress)
        .map_err(|e| LearnerError::file("writing", &dir.progress(), e))?;
    let counters_tmp = temporary(&dir.progress());
    if let Err(e) = write_temporary(&counters_tmp, &counters, true) {
        let _ = std::fs::remove_file(&tmp);
        return Err(LearnerError::file("writing", &counters_tmp, e));
    }
    std::fs::rename(&tmp, dir.checkpoint_tensors())
        .map_err(|e| LearnerError::file("saving", &tmp, e))?;
    std::fs::rename(&counters_tmp, dir.progress())
        .map_err(|e| LearnerError::file("writing", &dir.progress(), e))
}

/// Loads the run's checkpoint into `agent`, if there is one.
pub fn load_checkpoint(dir: &RunDir, agent: &mut Agent) -> Result<Option<Progress>> {
    let (tensors, counters) = (dir.checkpoint_tensors(), dir.progress());
    if !tensors.exists() || !counters.exists() {
        return Ok(None);
    }
    let mut state = Tensor::load_multi_with_device(&tensors, agent.vs.device())
        .map_err(|e| LearnerError::file("reading", &tensors, e))?;
    verify(&tensors, &mut state).map_err(|e| LearnerError::file("reading", &tensors, e))?;
    agent
        .load_state(state)
        .map_err(|e| LearnerError::file("loading", &tensors, e))?;
    let progress: Progress = std::fs::read(&counters)
        .map_err(|e| e.to_string())
        .and_then(|bytes| serde_json::from_slice(&bytes).map_err(|e| e.to_string()))
        .map_err(|e| LearnerError::file("reading", &counters, e))?;
    Ok(Some(progress))
}

/// Loads only the network of a run's checkpoint (for evaluation).
pub fn load_network(
    dir: &RunDir,
    spec: &NetworkSpec,
    config: &AgentConfig,
    device: Device,
) -> Result<Agent> {
    let mut agent = Agent::new(spec.clone(), config.clone(), device, 0);
    match load_checkpoint(dir, &mut agent)? {
        Some(_) => Ok(agent),
        None => Err(LearnerError::NoCheckpoint(dir.checkpoint())),
    }
}
