//! The smallest Rust client of a running `vla-attc serve`: `GetInfo`, then one `Act` with
//! the server's default clutch and a seed, on a synthetic observation (a 32x32 RGB image for
//! every camera the server names, a fixed state, one instruction); prints the chunk and the
//! clutch's report as JSON.
//!
//! ```text
//! cargo run --example grpc_act -- [URL] [SEED] [FRAME]    (default http://127.0.0.1:50051 5 0)
//! ```
//!
//! `scripts/openpi-client-check.sh` runs it for the gRPC answer that openpi's own client
//! must get for the same observation (`tests/openpi_client_check.py` builds it the same way:
//! pixel `i` of camera `c` in frame `k` is `(7 i + 31 c + 13 k) mod 256`).

use vla_attc::proto as pb;
use vla_attc::proto::policy_service_client::PolicyServiceClient;

const SIDE: u32 = 32;
const STATE: [f32; 8] = [0.1, -0.2, 0.3, 0.0, 0.5, -0.6, 0.7, 1.0];

#[tokio::main(flavor = "current_thread")]
async fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let url = args
        .next()
        .unwrap_or_else(|| "http://127.0.0.1:50051".into());
    let seed: u64 = args.next().map_or(Ok(5), |s| s.parse())?;
    let frame: usize = args.next().map_or(Ok(0), |s| s.parse())?;

    let mut client = PolicyServiceClient::connect(url).await?;
    let info = client.get_info(pb::GetInfoRequest {}).await?.into_inner();
    let image = |c: usize, camera: &String| pb::Image {
        camera: camera.clone(),
        height: SIDE,
        width: SIDE,
        pixels: Some(pb::image::Pixels::Rgb8(
            (0..(SIDE * SIDE * 3) as usize)
                .map(|i| ((7 * i + 31 * c + 13 * frame) % 256) as u8)
                .collect(),
        )),
    };
    let observation = pb::Observation {
        images: info
            .cameras
            .iter()
            .enumerate()
            .map(|(c, cam)| image(c, cam))
            .collect(),
        state: STATE
            .iter()
            .copied()
            .cycle()
            .take(info.state_dim as usize)
            .collect(),
        instruction: "pick up the red cube".into(),
        token_ids: vec![],
    };
    let answer = client
        .act(pb::ActRequest {
            observation: Some(observation),
            seed: Some(seed),
            ..Default::default()
        })
        .await?
        .into_inner();
    let chunk = answer.chunk.ok_or("the answer has no chunk")?;
    let report = answer.deliberation.map(|d| {
        serde_json::json!({
            "triggered": d.triggered,
            "uncertainty": d.uncertainty,
            "candidates": d.candidates,
        })
    });
    let json = serde_json::json!({
        "horizon": chunk.horizon,
        "action_dim": chunk.action_dim,
        "values": chunk.values,
        "deliberation": report,
    });
    println!("{json}");
    Ok(())
}
