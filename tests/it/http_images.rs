//! The images API (upload, metadata, download, delete, limits, errors) and the depthToCloud and
//! stereo jobs over HTTP.

use pointd::algo::render::scenes;
use pointd::cloud::image::{Image, Pixels};
use pointd::io::image::{decode, encode_pfm, encode_png};
use serde_json::{Value, json};
use sha2::{Digest, Sha256};

use crate::algo_stereo::{BASELINE, CAM};
use crate::common::*;

fn png(img: &Image) -> Vec<u8> {
    let mut out = Vec::new();
    encode_png(img, &mut out).unwrap();
    out
}

async fn upload_image(srv: &TestServer, bytes: Vec<u8>, name: &str) -> String {
    let (status, body) = post_bytes(srv, &format!("/v1/images?name={name}"), bytes).await;
    assert_eq!(status, 201, "{body}");
    body["id"].as_str().unwrap().to_string()
}

pub(crate) fn stereo_pair() -> (Vec<u8>, Vec<u8>, pointd::algo::render::StereoRender) {
    let r = scenes::boxes(7).render_stereo(&CAM, BASELINE, 3);
    let to_png = |v: &[f32]| {
        let px = v
            .iter()
            .map(|&x| x.round().clamp(0.0, 255.0) as u8)
            .collect();
        png(&Image::grey(CAM.width, CAM.height, Pixels::U8(px)).unwrap())
    };
    (to_png(&r.left), to_png(&r.right), r)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn upload_inspect_download_delete() {
    let srv = TestServer::start().await;
    let depth = std::fs::read(data("depth/depth.png")).unwrap();
    let id = upload_image(&srv, depth.clone(), "depth").await;
    let rec = get_json(&srv, &format!("/v1/images/{id}")).await;
    assert_eq!(rec["name"], "depth");
    assert_eq!(rec["format"], "png");
    assert_eq!(
        (
            &rec["width"],
            &rec["height"],
            &rec["channels"],
            &rec["bitDepth"]
        ),
        (&json!(64), &json!(48), &json!(1), &json!(16))
    );
    assert_eq!(rec["sizeBytes"], depth.len());
    assert_eq!(rec["sha256"], hex::encode(Sha256::digest(&depth)));
    let list = get_json(&srv, "/v1/images").await;
    assert!(
        list["items"]
            .as_array()
            .unwrap()
            .iter()
            .any(|i| i["id"] == id.as_str())
    );
    let r = client()
        .get(srv.url(&format!("/v1/images/{id}/data")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["content-type"], "image/png");
    assert_eq!(r.bytes().await.unwrap().to_vec(), depth);
    let colour = std::fs::read(data("depth/color.png")).unwrap();
    let cid = upload_image(&srv, colour, "color").await;
    let crec = get_json(&srv, &format!("/v1/images/{cid}")).await;
    assert_eq!(
        (&crec["channels"], &crec["bitDepth"]),
        (&json!(3), &json!(8))
    );
    let del = client()
        .delete(srv.url(&format!("/v1/images/{id}")))
        .send()
        .await
        .unwrap();
    assert_eq!(del.status(), 204);
    let gone = client()
        .get(srv.url(&format!("/v1/images/{id}")))
        .send()
        .await
        .unwrap();
    assert_eq!(gone.status(), 404);
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn float_tiff_and_pfm_are_read() {
    let srv = TestServer::start().await;
    let values: Vec<f32> = (0..12).map(|i| i as f32 * 0.25).collect();
    let mut tiff_bytes = std::io::Cursor::new(Vec::new());
    tiff::encoder::TiffEncoder::new(&mut tiff_bytes)
        .unwrap()
        .write_image::<tiff::encoder::colortype::Gray32Float>(4, 3, &values)
        .unwrap();
    let tiff_bytes = tiff_bytes.into_inner();
    let img = decode(&tiff_bytes, u64::MAX).unwrap().1;
    assert_eq!(img.pixels, Pixels::F32(values.clone()));
    let id = upload_image(&srv, tiff_bytes, "t").await;
    let rec = get_json(&srv, &format!("/v1/images/{id}")).await;
    assert_eq!(
        (&rec["format"], &rec["bitDepth"]),
        (&json!("tiff"), &json!(32))
    );
    let mut pfm = Vec::new();
    encode_pfm(
        &Image::grey(4, 3, Pixels::F32(values.clone())).unwrap(),
        &mut pfm,
    )
    .unwrap();
    assert_eq!(
        decode(&pfm, u64::MAX).unwrap().1.pixels,
        Pixels::F32(values)
    );
    let id = upload_image(&srv, pfm, "p").await;
    let rec = get_json(&srv, &format!("/v1/images/{id}")).await;
    assert_eq!(
        (&rec["format"], &rec["width"], &rec["height"]),
        (&json!("pfm"), &json!(4), &json!(3))
    );
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn bad_uploads_get_clear_errors() {
    let srv = TestServer::start_with(|c| {
        c.max_upload_bytes = 20_000;
        c.max_job_points = 5000;
    })
    .await;
    let (s, b) = post_bytes(&srv, "/v1/images?name=x", b"hello, not an image".to_vec()).await;
    assert_eq!(
        (s, b["error"]["code"].as_str()),
        (415, Some("unsupported_format")),
        "{b}"
    );
    let mut broken = b"\x89PNG\r\n\x1a\n".to_vec();
    broken.extend_from_slice(&[0u8; 40]);
    let (s, b) = post_bytes(&srv, "/v1/images?name=x", broken).await;
    assert_eq!(
        (s, b["error"]["code"].as_str()),
        (422, Some("malformed_image")),
        "{b}"
    );
    let (s, b) = post_bytes(&srv, "/v1/images?name=x", b"Pf\n4 x\n-1\n".to_vec()).await;
    assert_eq!(s, 422, "{b}");
    assert!(
        b["error"]["message"].as_str().unwrap().contains("height"),
        "{b}"
    );
    let (s, b) = post_bytes(&srv, "/v1/images?name=x", b"Pf\n4 3\n-1\n\0\0\0\0".to_vec()).await;
    assert_eq!(s, 422, "{b}");
    let (s, b) = post_bytes(&srv, "/v1/images?name=x", Vec::new()).await;
    assert_eq!(s, 422, "{b}");
    // 100 × 100 = 10 000 pixels, over the 5 000 limit: refused from the header.
    let big = png(&Image::grey(100, 100, Pixels::U8(vec![0; 10_000])).unwrap());
    assert!(big.len() < 20_000);
    let (s, b) = post_bytes(&srv, "/v1/images?name=x", big).await;
    assert_eq!(
        (s, b["error"]["code"].as_str()),
        (413, Some("payload_too_large")),
        "{b}"
    );
    let (s, b) = post_bytes(&srv, "/v1/images?name=x", vec![7u8; 30_000]).await;
    assert_eq!(
        (s, b["error"]["code"].as_str()),
        (413, Some("payload_too_large")),
        "{b}"
    );
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn depth_to_cloud_over_http_matches_open3d() {
    let srv = TestServer::start().await;
    let r: Value = serde_json::from_str(
        &std::fs::read_to_string(data("depth/open3d_reference.json")).unwrap(),
    )
    .unwrap();
    let depth = upload_image(&srv, std::fs::read(data("depth/depth.png")).unwrap(), "d").await;
    let color = upload_image(&srv, std::fs::read(data("depth/color.png")).unwrap(), "c").await;
    let params = json!({"fx": r["fx"], "fy": r["fy"], "cx": r["cx"], "cy": r["cy"], "extrinsic": r["extrinsic"]});
    let job = run_job(
        &srv,
        json!({"type": "depthToCloud", "inputs": {"depth": depth, "color": color}, "params": params}),
    )
    .await;
    assert_eq!(job["status"], "succeeded", "{job}");
    assert_eq!(job["params"]["depthScale"], 1000.0);
    assert_eq!(job["params"]["depthTrunc"], 3.0);
    let cloud_id = job["result"]["clouds"][0].as_str().unwrap();
    let cloud = decode_ply(&download(&srv, cloud_id, None).await);
    let expected = r["colored"].as_array().unwrap();
    assert_eq!(cloud.len(), expected.len());
    for (p, e) in cloud.positions.iter().zip(expected) {
        for k in 0..3 {
            assert!((p[k] - e[k].as_f64().unwrap()).abs() < 1e-9);
        }
    }
    let colors = cloud.colors().expect("colours carried over");
    let want = r["colors"].as_array().unwrap();
    for (c, w) in colors.iter().zip(want) {
        for k in 0..3 {
            assert_eq!(c[k], w[k].as_f64().unwrap());
        }
    }
    // Input validation: required role, wrong role, unknown image.
    for (inputs, field) in [
        (json!({}), "inputs.depth"),
        (json!({"depth": depth, "left": color}), "inputs.left"),
        (json!({"depth": depth, "cloud": "cld_x"}), "inputs.cloud"),
    ] {
        assert_invalid(
            &srv,
            &json!({"type": "depthToCloud", "inputs": inputs, "params": params}),
            field,
        )
        .await;
    }
    let (status, _) = post_json(
        &srv,
        "/v1/jobs",
        &json!({"type": "depthToCloud", "inputs": {"depth": "img_nope"}, "params": params}),
    )
    .await;
    assert_eq!(status, 404);
    let (status, _) = post_json(
        &srv,
        "/v1/jobs",
        &json!({"type": "depthToCloud", "inputs": {"depth": depth}, "params": {"fx": 1}}),
    )
    .await;
    assert_eq!(status, 400);
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn stereo_over_http_gives_disparity_png_and_cloud() {
    let srv = TestServer::start().await;
    let (l, rt, truth) = stereo_pair();
    let left = upload_image(&srv, l, "left").await;
    let right = upload_image(&srv, rt, "right").await;
    let job = run_job(
        &srv,
        json!({"type": "stereo", "inputs": {"left": left, "right": right},
               "params": {"focalLength": CAM.f, "baseline": BASELINE, "cx": CAM.cx, "cy": CAM.cy, "numDisparities": 32}}),
    )
    .await;
    assert_eq!(job["status"], "succeeded", "{job}");
    let art = &job["result"]["artifacts"][0];
    assert_eq!(art["name"], "disparity.png");
    let bytes = client()
        .get(srv.url(art["href"].as_str().unwrap()))
        .send()
        .await
        .unwrap()
        .bytes()
        .await
        .unwrap();
    let disp = decode(&bytes, u64::MAX).unwrap().1;
    assert_eq!(
        (disp.width, disp.height, disp.bit_depth()),
        (CAM.width, CAM.height, 16)
    );
    let (mut valid, mut bad, mut n) = (0, 0, 0);
    for i in 0..CAM.width * CAM.height {
        if truth.occluded[i] {
            continue;
        }
        n += 1;
        let v = disp.sample(i);
        if v > 0.0 {
            valid += 1;
            if (v / 16.0 - truth.disparity[i]).abs() > 1.0 {
                bad += 1;
            }
        }
    }
    let (bad_rate, density) = (bad as f64 / valid as f64, valid as f64 / n as f64);
    assert!(
        bad_rate <= 0.05 && density >= 0.9,
        "bad {bad_rate} density {density}"
    );
    let cloud_id = job["result"]["clouds"][0].as_str().unwrap();
    let cloud = decode_ply(&download(&srv, cloud_id, None).await);
    assert_eq!(
        cloud.len() as u64,
        job["result"]["summary"]["validPixels"].as_u64().unwrap()
    );
    // Every point's depth is f·B/d of its disparity.
    let d = cloud.field("disparity").unwrap();
    for i in 0..cloud.len() {
        let z = CAM.f * BASELINE / d.data.get_f64(i);
        assert!((cloud.positions[i][2] - z).abs() < 1e-9 * z);
    }
    // A mismatched pair fails the job with invalid_input; bad params are refused up front.
    let small = upload_image(
        &srv,
        png(&Image::grey(8, 8, Pixels::U8(vec![1; 64])).unwrap()),
        "small",
    )
    .await;
    let job = run_job(
        &srv,
        json!({"type": "stereo", "inputs": {"left": left, "right": small},
               "params": {"focalLength": 300, "baseline": 0.1}}),
    )
    .await;
    assert_eq!(job["status"], "failed");
    assert_eq!(job["error"]["code"], "invalid_input", "{job}");
    let stereo = |params: Value| json!({"type": "stereo", "inputs": {"left": left, "right": right}, "params": params});
    for (params, field) in [
        (
            json!({"focalLength": 300, "baseline": 0.1, "numDisparities": 0}),
            "numDisparities",
        ),
        (
            json!({"focalLength": 300, "baseline": 0.1, "blockSize": 4}),
            "blockSize",
        ),
        (
            json!({"focalLength": 300, "baseline": 0.1, "p1": 50, "p2": 20}),
            "p2",
        ),
    ] {
        let b = assert_invalid(&srv, &stereo(params), field).await;
        assert!(
            b["error"]["message"].as_str().unwrap().contains(field),
            "{b}"
        );
    }
    // A missing required param: the message names it.
    let (status, b) = post_json(&srv, "/v1/jobs", &stereo(json!({"baseline": 0.1}))).await;
    assert_eq!(status, 400);
    assert!(
        b["error"]["message"]
            .as_str()
            .unwrap()
            .contains("focalLength"),
        "{b}"
    );
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn image_in_use_cannot_be_deleted() {
    let srv = TestServer::start_with(|c| c.workers = 1).await;
    let (l, r, _) = stereo_pair();
    let left = upload_image(&srv, l, "left").await;
    let right = upload_image(&srv, r, "right").await;
    // Several jobs queue behind one worker, so the images stay inputs of an unfinished job.
    let mut ids = Vec::new();
    for _ in 0..3 {
        ids.push(
            submit_job(
                &srv,
                &json!({"type": "stereo", "inputs": {"left": left, "right": right},
                        "params": {"focalLength": 300, "baseline": 0.1, "numDisparities": 128}}),
            )
            .await,
        );
    }
    let del = client()
        .delete(srv.url(&format!("/v1/images/{left}")))
        .send()
        .await
        .unwrap();
    assert_eq!(del.status(), 409);
    let b: Value = del.json().await.unwrap();
    assert_eq!(b["error"]["code"], "conflict");
    for j in &ids {
        cancel_job(&srv, j).await;
        wait_job(&srv, j).await;
    }
    let del = client()
        .delete(srv.url(&format!("/v1/images/{left}")))
        .send()
        .await
        .unwrap();
    assert_eq!(del.status(), 204);
    srv.stop().await;
}
