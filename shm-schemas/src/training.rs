//! What crosses shared memory only in a training run (docs/protocol.md,
//! "Training"): episode ends and window ends from the daemon to the learner,
//! and each new policy version's weights from the learner to everyone.

wire_record! {
/// One vehicle's close of an episode (daemon -> learner, `outcomes`): the
/// reward of its last decision, which no later observation carries.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct EpisodeEnd {
    pub episode: u64,
    pub world: u32,
    pub vehicle: u32,
    /// Decisions the vehicle made in the episode.
    pub decisions: u32,
    /// Reward realised by its last decision (0 where none was).
    pub final_reward: f32,
    /// The episode's payload requests, deliveries and fleet reward (the
    /// same on every vehicle's record of one episode).
    pub requests: u32,
    pub delivered: u32,
    pub fleet_reward: f32,
    pub n_vehicles: u32,
}
}

/// u64 words of one [`EpisodeEnd`].
pub const EPISODE_END_WORDS: usize = std::mem::size_of::<EpisodeEnd>() / 8;

/// The close of a training window (daemon -> learner, `window`): every
/// observation, boundary observation and episode end of window `version`
/// has been sent before it.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct WindowEnd {
    /// The window, the same number as the policy version that acted in it.
    pub version: u64,
    /// Observations published for acting in the window, every shard.
    pub decisions: u64,
    /// Boundary observations published at its close.
    pub boundary: u64,
    /// Episodes finished in the window.
    pub episodes: u64,
    /// Observations the daemon answered with the fallback (missing or bad actions).
    pub fallbacks: u64,
}

pub const WINDOW_END_WORDS: usize = std::mem::size_of::<WindowEnd>() / 8;

/// The interval (in versions) at which the learner checkpoints and the
/// daemon saves every world's state with it, unless a run's config says
/// otherwise: the two must agree.
pub const DEFAULT_CHECKPOINT_EVERY: u64 = 25;

/// "SKYW": the first word of a weights sample.
pub const WEIGHTS_MAGIC: u32 = u32::from_le_bytes(*b"SKYW");
/// Weights flag bit: the last version; no further window opens.
pub const WEIGHTS_LAST: u32 = 1;

/// The head of a weights sample (`weights`, `[u8]`): this header, then
/// `n_params` little-endian f32 in the order of `policy::weights::flatten`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct WeightsHeader {
    pub magic: u32,
    /// `policy::Architecture` index (0 Enc-Dec, 1 Enc-Dec masked, 2 HetGAT,
    /// 3 HetGCN, 4 Enc-Dec -dself, 5 Enc-Dec masked -dself, 6 Enc-Dec -ego,
    /// 7 Enc-Dec masked -ego, 8 Enc-Dec masked -ego -stay, 9 Enc-Dec -ego -stay).
    pub arch: u32,
    pub version: u64,
    pub n_params: u64,
    pub flags: u32,
    pub _reserved: u32,
    /// FNV-1a 64 over the parameter bytes.
    pub checksum: u64,
}

pub const WEIGHTS_HEADER_BYTES: usize = std::mem::size_of::<WeightsHeader>();

/// Why a weights sample cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WeightsMessageError {
    #[error("weights sample of {0} bytes is shorter than its header")]
    Short(usize),
    #[error("weights sample does not start with SKYW")]
    Magic,
    #[error("weights sample announces {announced} parameters but carries {carried}")]
    Length { announced: u64, carried: usize },
    #[error("weights sample checksum {got:#018x} differs from its header's {expected:#018x}")]
    Checksum { expected: u64, got: u64 },
}

/// Writes header and parameters as one weights message.
pub fn encode_weights(arch: u32, version: u64, flags: u32, params: &[f32]) -> Vec<u8> {
    let mut body = Vec::with_capacity(params.len() * 4);
    for p in params {
        body.extend_from_slice(&p.to_le_bytes());
    }
    let header = WeightsHeader {
        magic: WEIGHTS_MAGIC,
        arch,
        version,
        n_params: params.len() as u64,
        flags,
        _reserved: 0,
        checksum: crate::fnv1a(&body),
    };
    let mut out = bytemuck::bytes_of(&header).to_vec();
    out.extend_from_slice(&body);
    out
}

/// Reads a weights message, checking its magic, length and checksum.
pub fn decode_weights(bytes: &[u8]) -> Result<(WeightsHeader, Vec<f32>), WeightsMessageError> {
    let header = decode_weights_header(bytes)?;
    let body = &bytes[WEIGHTS_HEADER_BYTES..];
    if body.len() as u64 != header.n_params.saturating_mul(4) {
        return Err(WeightsMessageError::Length {
            announced: header.n_params,
            carried: body.len() / 4,
        });
    }
    let got = crate::fnv1a(body);
    if got != header.checksum {
        return Err(WeightsMessageError::Checksum {
            expected: header.checksum,
            got,
        });
    }
    let params = body
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    Ok((header, params))
}

/// A weights sample's header alone, checked as far as it goes (its length
/// and magic): what a reader that does not load the parameters (the
/// daemon, which only follows versions) needs.
pub fn decode_weights_header(bytes: &[u8]) -> Result<WeightsHeader, WeightsMessageError> {
    if bytes.len() < WEIGHTS_HEADER_BYTES {
        return Err(WeightsMessageError::Short(bytes.len()));
    }
    let header: WeightsHeader = bytemuck::pod_read_unaligned(&bytes[..WEIGHTS_HEADER_BYTES]);
    if header.magic != WEIGHTS_MAGIC {
        return Err(WeightsMessageError::Magic);
    }
    Ok(header)
}

/// A training checkpoint's files, shared by the processes that write them
/// (the daemon its worlds, the learner its state) and the launcher that
/// finds the newest whole one: version `version`'s folder under `dir`.
pub fn checkpoint_folder(dir: &std::path::Path, version: u64) -> std::path::PathBuf {
    dir.join(format!("v{version:05}"))
}

/// World `world`'s state in version `version`'s checkpoint.
pub fn checkpoint_world_file(
    dir: &std::path::Path,
    version: u64,
    world: u32,
) -> std::path::PathBuf {
    checkpoint_folder(dir, version).join(format!("world-{world}.json"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn records_are_whole_words() {
        assert_eq!(std::mem::size_of::<EpisodeEnd>(), 40);
        assert_eq!(std::mem::size_of::<WindowEnd>(), 40);
        assert_eq!(WEIGHTS_HEADER_BYTES, 40);
    }

    #[test]
    fn weights_round_trip_and_refuse_damage() {
        let params = [1.0f32, -2.5, 3.25e-7];
        let bytes = encode_weights(1, 7, WEIGHTS_LAST, &params);
        let (h, back) = decode_weights(&bytes).unwrap();
        assert_eq!((h.arch, h.version, h.flags), (1, 7, WEIGHTS_LAST));
        assert_eq!(back, params);
        let mut bad = bytes.clone();
        *bad.last_mut().unwrap() ^= 1;
        assert!(matches!(
            decode_weights(&bad),
            Err(WeightsMessageError::Checksum { .. })
        ));
        assert!(matches!(
            decode_weights(&bytes[..bytes.len() - 4]),
            Err(WeightsMessageError::Length { .. })
        ));
        assert!(matches!(
            decode_weights(&bytes[..8]),
            Err(WeightsMessageError::Short(8))
        ));
        let mut foreign = bytes;
        foreign[0] = b'X';
        assert_eq!(decode_weights(&foreign), Err(WeightsMessageError::Magic));
    }
}
