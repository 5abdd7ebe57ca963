//! One stored episode as the episode log writes it: a protobuf `opr.StoredEpisode`
//! (`proto/opr/episode.proto`), whose compiled schema the log stores in every file, so any MCAP
//! tool decodes it. Reading turns a record back into the trajectory message the actor sent.

use crate::store::RetentionKey;
use opr_proto::traj::{ObsDtype, TrajKind, TrajShape, TrajView, TrajWriter};
use opr_proto::{AlignedBuf, MAX_ACTIONS};
use prost::Message;

/// The types prost generated from `proto/opr/episode.proto`.
pub mod pb {
    include!(concat!(env!("OUT_DIR"), "/opr.rs"));
}

/// `proto/opr/episode.proto` compiled to a `FileDescriptorSet`: the MCAP schema record's data.
pub const DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/episode_descriptor.bin"));
/// The schema's name in the MCAP file: the message's full protobuf name.
pub const SCHEMA_NAME: &str = "opr.StoredEpisode";

/// Why a logged record is not an episode this server could have stored.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("an episode record does not decode as opr.StoredEpisode: {0}")]
    Decode(#[from] prost::DecodeError),
    #[error("an episode record's {field} holds {got} values, its shape needs {want}")]
    Length { field: &'static str, got: usize, want: usize },
    #[error("an episode record's {0}")]
    Shape(String),
    #[error("an episode record rebuilds to a message that is refused: {0}")]
    Refused(#[from] opr_proto::reject::Reject),
}

fn dtype_to_pb(d: ObsDtype) -> pb::ObsDtype {
    match d {
        ObsDtype::U8 => pb::ObsDtype::U8,
        ObsDtype::F32 => pb::ObsDtype::F32,
    }
}

/// Encodes an episode (a validated trajectory message) with the store's sequence number and key.
pub fn encode(seq: u64, key: RetentionKey, view: &TrajView, out: &mut Vec<u8>) {
    let (h, shape) = (view.header, view.shape);
    let u8_obs = shape.obs_dtype == ObsDtype::U8;
    let record = pb::StoredEpisode {
        seq,
        retention_rank: key.0,
        retention_tiebreak: key.1,
        target: h.target_id,
        actor_id: h.actor_id,
        agent_id: view.agent_ids()[0],
        policy_version: h.policy_version,
        episode_return: h.episode_return,
        path_length: h.path_length,
        success: view.success(),
        length: shape.steps as u32,
        num_actions: shape.num_actions as u32,
        obs_len: shape.obs_len as u32,
        obs_dtype: dtype_to_pb(shape.obs_dtype) as i32,
        observations_u8: if u8_obs { view.obs_bytes().to_vec() } else { Vec::new() },
        observations_f32: if u8_obs { Vec::new() } else { view.obs_f32().to_vec() },
        actions: view.actions().iter().map(|&a| a as u32).collect(),
        rewards: view.rewards().to_vec(),
        flags: view.flags().iter().map(|&f| f as u32).collect(),
        mu: view.mu().to_vec(),
        q: view.q().to_vec(),
        episode_ids: view.episode_ids().to_vec(),
    };
    out.reserve(record.encoded_len());
    // Encoding into a Vec cannot run out of room.
    record.encode(out).expect("a Vec grows as needed");
}

/// One decoded record: the store's sequence number and key, and the episode message rebuilt.
#[derive(Debug)]
pub struct DecodedEpisode {
    pub seq: u64,
    pub key: RetentionKey,
    pub message: AlignedBuf,
}

/// Decodes a record and rebuilds the trajectory message. Every length is checked against the shape
/// the record declares and the rebuilt message's layout against its header, so a damaged record is
/// an error, never a panic. Its values are not checked here: a resume validates each episode as a
/// received one ([`crate::store::EpisodeStore::restore`]) and leaves out, by name, one that fails
/// (another world's, or one logged by a version that checked less), rather than the whole chunk.
pub fn decode(data: &[u8]) -> Result<DecodedEpisode, RecordError> {
    let r = pb::StoredEpisode::decode(data)?;
    let steps = r.length as usize;
    let obs_dtype = match pb::ObsDtype::try_from(r.obs_dtype) {
        Ok(pb::ObsDtype::U8) => ObsDtype::U8,
        Ok(pb::ObsDtype::F32) => ObsDtype::F32,
        _ => return Err(RecordError::Shape(format!("observation dtype {} is not u8 or f32", r.obs_dtype))),
    };
    if steps == 0 || steps > u16::MAX as usize || r.num_actions == 0 || r.num_actions as usize > MAX_ACTIONS {
        return Err(RecordError::Shape(format!("shape ({steps} steps, {} actions) is out of range", r.num_actions)));
    }
    let shape = TrajShape { agents: 1, steps, obs_len: r.obs_len as usize, obs_dtype, num_actions: r.num_actions as usize, state_len: 0 };
    let obs_values = (steps + 1).checked_mul(shape.obs_len).ok_or_else(|| RecordError::Shape(format!("{} observations of {} values overflow", steps + 1, r.obs_len)))?;
    let rows = steps * shape.num_actions;
    let check = |field, got: usize, want: usize| if got == want { Ok(()) } else { Err(RecordError::Length { field, got, want }) };
    match obs_dtype {
        ObsDtype::U8 => check("observations_u8", r.observations_u8.len(), obs_values)?,
        ObsDtype::F32 => check("observations_f32", r.observations_f32.len(), obs_values)?,
    }
    check("actions", r.actions.len(), steps)?;
    check("rewards", r.rewards.len(), steps)?;
    check("flags", r.flags.len(), steps)?;
    check("mu", r.mu.len(), rows)?;
    check("q", r.q.len(), rows)?;
    check("episode_ids", r.episode_ids.len(), steps)?;
    let bytes = |field: &str, xs: &[u32]| xs.iter().map(|&x| u8::try_from(x).map_err(|_| RecordError::Shape(format!("{field} value {x} does not fit a byte")))).collect::<Result<Vec<u8>, _>>();
    let (actions, flags) = (bytes("actions", &r.actions)?, bytes("flags", &r.flags)?);
    let obs: &[u8] = match obs_dtype {
        ObsDtype::U8 => &r.observations_u8,
        ObsDtype::F32 => bytemuck::cast_slice(&r.observations_f32),
    };
    let mut message = AlignedBuf::zeroed(shape.total_len());
    let mut w = TrajWriter::new(message.as_mut_bytes(), TrajKind::Episode, shape).map_err(|e| RecordError::Shape(e.to_string()))?;
    w.set_meta(r.target, r.actor_id, r.policy_version);
    w.set_episode_summary(r.episode_return, r.path_length, r.success);
    w.set_agent_ids(&[r.agent_id]);
    w.set_sections(&r.episode_ids, obs, &actions, &r.rewards, &flags, &r.mu, &r.q);
    TrajView::parse_layout(message.as_bytes(), &opr_proto::traj::Expect::any())?;
    Ok(DecodedEpisode { seq: r.seq, key: (r.retention_rank, r.retention_tiebreak), message })
}

#[cfg(test)]
mod tests {
    use super::*;
    use opr_proto::reject::RejectReason;
    use opr_proto::traj::{Expect, FLAG_DONE, FLAG_SUCCESS};
    use proptest::prelude::*;

    fn episode(dtype: ObsDtype, steps: usize) -> AlignedBuf {
        let shape = TrajShape { agents: 1, steps, obs_len: 5, obs_dtype: dtype, num_actions: 3, state_len: 0 };
        let mut buf = AlignedBuf::zeroed(shape.total_len());
        let mut w = TrajWriter::new(buf.as_mut_bytes(), TrajKind::Episode, shape).unwrap();
        w.set_meta(2, 7, 123_456_789_012);
        w.set_agent_ids(&[19]);
        let reward = |t: usize| match dtype {
            ObsDtype::U8 => -0.5 * t as f32,
            ObsDtype::F32 => 0.25,
        };
        // Added from +0.0 as an actor does (a float sum() starts at −0.0, which protobuf writes as 0).
        w.set_episode_summary((0..steps).map(reward).fold(0.0, |s, r| s + r), 3.5, true);
        for t in 0..steps {
            let flags = if t + 1 == steps { FLAG_DONE | FLAG_SUCCESS } else { 0 };
            let mu = [0.1, 0.2 + 0.01 * t as f32, 0.7 - 0.01 * t as f32];
            match dtype {
                ObsDtype::U8 => w.set_step(t, 0, 40 + t as u32, &[t as u8, 1, 2, 3, 255], (t % 3) as u8, reward(t), flags, &mu, &[1.0, -2.0, t as f32]),
                ObsDtype::F32 => w.set_step(t, 0, 40, &[t as f32, -1.5, 2.25, 1e-7, 3.0e5], (t % 3) as u8, reward(t), flags, &mu, &[0.0; 3]),
            }
        }
        match dtype {
            ObsDtype::U8 => w.set_bootstrap_obs(0, &[9u8; 5]),
            ObsDtype::F32 => w.set_bootstrap_obs(0, &[-9.0f32; 5]),
        }
        buf
    }

    fn encoded(buf: &AlignedBuf) -> Vec<u8> {
        let view = TrajView::parse(buf.as_bytes(), &Expect::any()).unwrap();
        let mut out = Vec::new();
        encode(31, (u64::MAX - 3, 8), &view, &mut out);
        out
    }

    #[test]
    fn a_record_rebuilds_the_episode_message_byte_for_byte_for_either_observation_type() {
        for dtype in [ObsDtype::U8, ObsDtype::F32] {
            for steps in [1, 2, 17] {
                let buf = episode(dtype, steps);
                let back = decode(&encoded(&buf)).unwrap();
                assert_eq!((back.seq, back.key), (31, (u64::MAX - 3, 8)));
                assert_eq!(back.message.as_bytes(), buf.as_bytes(), "{dtype:?}, {steps} steps");
            }
        }
    }

    #[test]
    fn the_record_holds_each_value_in_the_field_the_schema_names() {
        let buf = episode(ObsDtype::U8, 4);
        let r = pb::StoredEpisode::decode(encoded(&buf).as_slice()).unwrap();
        assert_eq!((r.target, r.actor_id, r.agent_id, r.policy_version, r.length, r.num_actions, r.obs_len), (2, 7, 19, 123_456_789_012, 4, 3, 5));
        assert_eq!((r.episode_return, r.path_length, r.success, r.obs_dtype), (-3.0, 3.5, true, pb::ObsDtype::U8 as i32));
        assert_eq!(r.actions, [0, 1, 2, 0]);
        assert_eq!(r.rewards, [0.0, -0.5, -1.0, -1.5]);
        assert_eq!(r.flags, [0, 0, 0, (FLAG_DONE | FLAG_SUCCESS) as u32]);
        assert_eq!(r.episode_ids, [40, 41, 42, 43]);
        assert_eq!(&r.mu[3..6], &[0.1, 0.2 + 0.01, 0.7 - 0.01]);
        assert_eq!(&r.q[9..12], &[1.0, -2.0, 3.0]);
        assert_eq!(r.observations_u8.len(), 5 * 5);
        assert_eq!(&r.observations_u8[5..10], &[1, 1, 2, 3, 255]);
        assert_eq!(&r.observations_u8[20..], &[9; 5]);
        assert!(r.observations_f32.is_empty());
    }

    #[test]
    fn the_stored_schema_is_the_message_prost_encodes() {
        let set = <prost_types::FileDescriptorSet as Message>::decode(DESCRIPTOR_SET).unwrap();
        let file = set.file.iter().find(|f| f.package() == "opr").unwrap();
        let message = file.message_type.iter().find(|m| format!("opr.{}", m.name()) == SCHEMA_NAME).unwrap();
        let fields: Vec<(i32, &str)> = message.field.iter().map(|f| (f.number(), f.name())).collect();
        assert_eq!(fields.len(), 22);
        assert!(fields.contains(&(15, "observations_u8")) && fields.contains(&(20, "mu")) && fields.contains(&(1, "seq")), "{fields:?}");
        // Every field the encoder writes for a full record is one the schema declares.
        let data = encoded(&episode(ObsDtype::F32, 3)).as_slice().to_vec();
        let mut tags = Vec::new();
        let mut buf = &mut data.as_slice();
        while !buf.is_empty() {
            let (tag, wire) = prost::encoding::decode_key(&mut buf).unwrap();
            tags.push(tag as i32);
            prost::encoding::skip_field(wire, tag, &mut buf, prost::encoding::DecodeContext::default()).unwrap();
        }
        assert!(tags.iter().all(|t| fields.iter().any(|(n, _)| n == t)), "{tags:?}");
        assert!(tags.len() >= 20, "{tags:?}");
    }

    #[test]
    fn a_record_whose_arrays_do_not_fit_its_shape_is_refused_by_name() {
        let buf = episode(ObsDtype::U8, 4);
        let good = pb::StoredEpisode::decode(encoded(&buf).as_slice()).unwrap();
        let cases: Vec<(Box<dyn Fn(&mut pb::StoredEpisode)>, &str)> = vec![
            (Box::new(|r| r.mu.pop().map(drop).unwrap()), "mu holds 11 values, its shape needs 12"),
            (Box::new(|r| r.observations_u8.push(0)), "observations_u8 holds 26"),
            (Box::new(|r| r.length = 5), "observations_u8 holds 25 values, its shape needs 30"),
            (Box::new(|r| r.q.push(0.0)), "q holds 13 values"),
            (Box::new(|r| r.episode_ids.clear()), "episode_ids holds 0 values, its shape needs 4"),
            (Box::new(|r| r.length = 0), "out of range"),
            (Box::new(|r| r.num_actions = 200), "out of range"),
            (Box::new(|r| r.obs_dtype = 9), "dtype 9"),
            (Box::new(|r| r.obs_len = u32::MAX), "holds 25 values"),
            (Box::new(|r| r.actions[1] = 300), "actions value 300"),
        ];
        for (damage, want) in cases {
            let mut r = good.clone();
            damage(&mut r);
            let err = decode(&r.encode_to_vec()).unwrap_err().to_string();
            assert!(err.contains(want), "{err:?} lacks {want:?}");
        }
        // Values that fit the shape but not a valid episode decode; the validation a resume runs
        // on each episode then refuses them by name (so one such record costs only itself).
        let invalid: Vec<(Box<dyn Fn(&mut pb::StoredEpisode)>, RejectReason)> = vec![
            (Box::new(|r| r.actions[1] = 3), RejectReason::ActionOutOfRange),
            (Box::new(|r| r.mu[0] = 0.5), RejectReason::BadPolicy),
            (Box::new(|r| r.episode_return = 7.0), RejectReason::BadField),
        ];
        for (damage, reason) in invalid {
            let mut r = good.clone();
            damage(&mut r);
            let back = decode(&r.encode_to_vec()).unwrap();
            assert_eq!(TrajView::parse(back.message.as_bytes(), &Expect::any()).unwrap_err().reason, reason);
        }
        assert!(decode(&encoded(&buf)[..100]).is_err());
    }

    proptest! {
        #[test]
        fn any_bytes_decode_to_an_error_or_a_well_formed_message(data in proptest::collection::vec(any::<u8>(), 0..400), cut in 0usize..2000, flip in 0usize..2000, bit in 0u8..8) {
            let _ = decode(&data);
            let mut good = encoded(&episode(ObsDtype::F32, 3));
            let cut = cut.min(good.len());
            let at = flip % good.len();
            good[at] ^= 1 << bit;
            for bytes in [&good[..], &good[..cut]] {
                if let Ok(e) = decode(bytes) {
                    // Whatever decodes is a message of the layout it claims (its values are the resume's to check).
                    prop_assert!(TrajView::parse_layout(e.message.as_bytes(), &Expect::any()).is_ok());
                }
            }
        }
    }
}
