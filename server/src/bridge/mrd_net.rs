//! The MRD listener (port 9002): one connection is one session. CONFIG_FILE,
//! CONFIG_TEXT, HEADER and TEXT are taken note of; each IMAGE is a navigator
//! and gets one TEXT reply (JSON, below); CLOSE is answered with the
//! outstanding replies and CLOSE, and ends the session.
//!
//! Reply TEXT (JSON object): `type` = "e3pose.prescription", `session_id`,
//! `index` (navigator index in the stack plan), `image_index` (as sent),
//! `status` (OK, LOW_CONFIDENCE, FALLBACK, ERROR), `reason`, and when the
//! reply follows a pose: `matrix` (row-major 4×4 of the prescribed slice
//! frame P̃ = T·P in LPS mm: columns read, phase, normal, centre), `plane`
//! (origin, read, phase, normal), `fov_centre`, `pose` (rotation row-major,
//! translation). Replies may come out of order (a superseded navigator is
//! answered at once); `index` and `image_index` say which image each answers.

use std::net::SocketAddr;
use std::sync::Arc;

use e3pose_proto::v1;
use serde_json::json;
use tokio::io::AsyncWriteExt;
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{Semaphore, mpsc};
use tokio::task::JoinSet;

use super::mrd::{
    MrdFramer, MrdImage, MrdLimits, MrdMessage, VoxelEncoding, encode_close, encode_text,
};
use super::{
    ReadError, attach_session, connection_permit, plane_matrix, read_message, record_exchange,
    reject,
};
use crate::app::App;
use crate::config::MrdConfig;
use crate::session::Session;
use crate::worker::JobResult;
use e3pose_core::nalgebra::Vector3;
use e3pose_engine::prescription::Reply;

const PROTOCOL: &str = "mrd";

#[derive(Debug)]
pub struct Mrd {
    app: Arc<App>,
    cfg: MrdConfig,
    limits: MrdLimits,
}

impl Mrd {
    pub fn new(app: Arc<App>, cfg: MrdConfig, max_voxels: u64) -> Arc<Self> {
        let limits = MrdLimits {
            max_text_bytes: (cfg.max_text_kib as u64) << 10,
            max_image_bytes: (cfg.max_message_mib as u64) << 20,
            max_voxels,
        };
        Arc::new(Self { app, cfg, limits })
    }
}

fn v3(v: &Vector3<f64>) -> serde_json::Value {
    json!([v.x, v.y, v.z])
}

/// The TEXT body answering one image.
pub fn reply_json(session_id: &str, reply: &Reply, image_index: u16) -> String {
    let mut o = json!({
        "type": "e3pose.prescription",
        "session_id": session_id,
        "index": reply.index,
        "image_index": image_index,
        "status": reply.status.name(),
        "reason": reply.reason,
    });
    if let Some(m) = plane_matrix(reply) {
        o["matrix"] = json!(m.to_vec());
    }
    if let Some(f) = &reply.followed {
        let p = &f.next_plane;
        o["plane"] = json!({
            "origin": v3(&p.origin().coords), "read": v3(&p.read()), "phase": v3(&p.phase()), "normal": v3(&p.normal()),
        });
        o["fov_centre"] = v3(&f.fov_centre.coords);
        let r = f.pose.rotation.matrix();
        let rotation: Vec<f64> = (0..3)
            .flat_map(|i| (0..3).map(move |j| r[(i, j)]))
            .collect();
        o["pose"] = json!({"rotation": rotation, "translation": v3(&f.pose.translation)});
    }
    o.to_string()
}

fn error_json(
    session_id: &str,
    index: Option<u32>,
    image_index: Option<u16>,
    reason: &str,
) -> String {
    json!({
        "type": "e3pose.prescription",
        "session_id": session_id,
        "index": index,
        "image_index": image_index,
        "status": "ERROR",
        "reason": reason,
    })
    .to_string()
}

fn navigator(session: &Session, index: u32, img: &MrdImage) -> Result<v1::Navigator, String> {
    let v = img.volume().map_err(|e| e.to_string())?;
    let voxel_type = match v.encoding {
        VoxelEncoding::Int16 => v1::VoxelType::Int16,
        VoxelEncoding::Uint16 => v1::VoxelType::Uint16,
        VoxelEncoding::Float32 => v1::VoxelType::Float32,
    };
    Ok(v1::Navigator {
        session_id: session.id.clone(),
        index,
        // Siemens time stamps count 2.5 ms ticks.
        acquisition_time_s: img.header.acquisition_time_stamp as f64 * 2.5e-3,
        dims: v.dims.to_vec(),
        voxel_type: voxel_type as i32,
        voxels: v.voxels,
        affine: v.affine.to_vec(),
        previous_slice: None,
    })
}

async fn connection(mrd: Arc<Mrd>, stream: TcpStream, peer: SocketAddr) {
    let (mut rd, mut wr) = stream.into_split();
    let (session, owned) = match attach_session(
        &mrd.app,
        mrd.cfg.plan,
        &mrd.cfg.stack,
        format!("mrd {peer}"),
    )
    .await
    {
        Ok(s) => s,
        Err(e) => {
            reject(
                &mrd.app,
                PROTOCOL,
                "session",
                None,
                0,
                &peer,
                &e.to_string(),
            );
            let mut b = encode_text(&error_json("", None, None, &e.to_string()));
            b.extend_from_slice(&encode_close());
            let _ = wr.write_all(&b).await;
            return;
        }
    };
    tracing::info!(session = %session.id, %peer, "MRD connection");
    // One writer: replies leave in the order they are ready.
    let (out, mut out_rx) = mpsc::channel::<Vec<u8>>(64);
    let writer = tokio::spawn(async move {
        while let Some(b) = out_rx.recv().await {
            if wr.write_all(&b).await.is_err() {
                break;
            }
        }
        let _ = wr.shutdown().await;
    });
    let timeouts = mrd.cfg.timeouts();
    let mut framer = MrdFramer::new(mrd.limits);
    let mut buf = Vec::new();
    let mut pending: JoinSet<()> = JoinSet::new();
    let mut arrivals: u64 = 0;
    let mut closed_by_peer = false;
    loop {
        let next = read_message(&mut rd, &mut framer, &mut buf, &timeouts).await;
        let message = match next {
            Ok(Some(m)) => m,
            Ok(None) => {
                tracing::info!(session = %session.id, %peer, "MRD peer hung up without CLOSE");
                break;
            }
            Err(ReadError::Idle(d)) => {
                tracing::info!(session = %session.id, %peer, "MRD connection idle for {d:?}; closing");
                break;
            }
            Err(e) => {
                reject(
                    &mrd.app,
                    PROTOCOL,
                    e.kind(),
                    Some(&session),
                    0,
                    &peer,
                    &e.to_string(),
                );
                let _ = out
                    .send(encode_text(&error_json(
                        &session.id,
                        None,
                        None,
                        &e.to_string(),
                    )))
                    .await;
                break;
            }
        };
        match message {
            MrdMessage::Close => {
                closed_by_peer = true;
                record_exchange(&session, PROTOCOL, "CLOSE", "CLOSE", None);
                break;
            }
            MrdMessage::ConfigFile(name) => {
                tracing::info!(session = %session.id, config = %crate::untrusted::loggable(&name), "MRD CONFIG_FILE");
                record_exchange(&session, PROTOCOL, &format!("CONFIG_FILE {name}"), "", None);
            }
            MrdMessage::ConfigText(t) => {
                record_exchange(
                    &session,
                    PROTOCOL,
                    &format!("CONFIG_TEXT ({} bytes)", t.len()),
                    "",
                    None,
                );
            }
            // The XML may name the patient: note its size, keep it out of logs and records.
            MrdMessage::Header(x) => {
                record_exchange(
                    &session,
                    PROTOCOL,
                    &format!("HEADER ({} bytes)", x.len()),
                    "",
                    None,
                );
            }
            MrdMessage::Text(t) => {
                record_exchange(
                    &session,
                    PROTOCOL,
                    &format!("TEXT ({} bytes)", t.len()),
                    "",
                    None,
                );
            }
            MrdMessage::Image(img) => {
                let index = (arrivals % session.plan.len().max(1) as u64) as u32;
                arrivals += 1;
                let image_index = img.header.image_index;
                let nav = match navigator(&session, index, &img) {
                    Ok(n) => n,
                    Err(why) => {
                        reject(
                            &mrd.app,
                            PROTOCOL,
                            "image",
                            Some(&session),
                            index,
                            &peer,
                            &why,
                        );
                        let text = error_json(
                            &session.id,
                            Some(index),
                            Some(image_index),
                            &format!("invalid navigator: {why}"),
                        );
                        if out.send(encode_text(&text)).await.is_err() {
                            break;
                        }
                        continue;
                    }
                };
                let rx = mrd.app.enqueue(session.clone(), nav);
                let out = out.clone();
                let sid = session.id.clone();
                pending.spawn(async move {
                    let result: Result<JobResult, _> = rx.await;
                    let text = match result {
                        Ok(Ok(p)) => reply_json(&sid, &p, image_index),
                        Ok(Err(e)) => error_json(
                            &sid,
                            Some(index),
                            Some(image_index),
                            &format!("invalid navigator: {e}"),
                        ),
                        Err(_) => error_json(
                            &sid,
                            Some(index),
                            Some(image_index),
                            "worker stopped before answering",
                        ),
                    };
                    let _ = out.send(encode_text(&text)).await;
                });
            }
        }
    }
    // Every image gets its answer before CLOSE.
    while pending.join_next().await.is_some() {}
    let _ = out.send(encode_close()).await;
    drop(out);
    let _ = writer.await;
    if owned {
        let why = if closed_by_peer {
            "MRD CLOSE"
        } else {
            "MRD connection ended"
        };
        mrd.app
            .end_session(&session.id, why, crate::app::SessionEnd::default())
            .await;
    }
}

/// Accepts until `stop` turns true; then ends every connection.
pub async fn run(
    mrd: Arc<Mrd>,
    listener: TcpListener,
    mut stop: tokio::sync::watch::Receiver<bool>,
) {
    let slots = Arc::new(Semaphore::new(mrd.cfg.max_connections));
    let mut connections = JoinSet::new();
    loop {
        tokio::select! {
            _ = stop.wait_for(|s| *s) => break,
            accepted = listener.accept() => {
                let Ok((stream, peer)) = accepted else { continue };
                let Some(permit) = connection_permit(&slots) else {
                    reject(&mrd.app, PROTOCOL, "connections", None, 0, &peer, "too many MRD connections");
                    continue;
                };
                let m = mrd.clone();
                connections.spawn(async move {
                    connection(m, stream, peer).await;
                    drop(permit);
                });
            }
            Some(_) = connections.join_next(), if !connections.is_empty() => {}
        }
    }
    connections.shutdown().await;
}
