//! Tests of `shard.rs`.

use super::*;

/// Metadata naming format 2, whose rays carry their own origins, directions and pixels.
fn format_2() -> BTreeMap<String, String> {
    BTreeMap::from([("format".to_string(), FORMAT_V2.to_string())])
}

/// The ray tensors of a shard of `n` rays with K = 2, in format 2's layout.
fn ray_tensors(n: usize) -> Vec<Tensor> {
    let f = |k: usize| (0..n * k).map(|i| i as f32 * 0.5).collect::<Vec<f32>>();
    vec![
        Tensor::f32("origins", &[n, 3], &f(3)),
        Tensor::f32("dirs", &[n, 3], &f(3)),
        Tensor::u32("pixel", &[n, 3], &(0..3 * n as u32).collect::<Vec<_>>()),
        Tensor::f32("hit_t", &[n, 2], &f(2)),
        Tensor::f16("hit_rgb", &[n, 3], &f(3)),
        Tensor::u8("sample_alpha", &[n, 1], vec![0b1010; n]),
    ]
}

#[test]
fn round_trip_and_corruption_is_detected() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("s.safetensors");
    let t = vec![
        Tensor::f32("a", &[2, 3], &[1.0, 2.0, 3.0, 4.0, 5.0, f32::INFINITY]),
        Tensor::f16("b", &[2], &[0.5, -1.0]),
        Tensor::u32("c", &[2, 3], &[7, 8, 9, 10, 11, 12]),
        Tensor::u8("d", &[2, 1], vec![1, 2]),
    ];
    let mut meta = BTreeMap::new();
    meta.insert("k".into(), "v".into());
    let (bytes, data_sha) = encode(&t, meta);
    crate::dataset::files::write_atomic(&p, &bytes).unwrap();
    let streamed = dir.path().join("streamed.safetensors");
    let mut meta2 = BTreeMap::new();
    meta2.insert("k".into(), "v".into());
    // Streamed in uneven chunks, the way the baker writes: the same bytes as in memory.
    let sources: Vec<TensorSource> = t
        .iter()
        .map(|x| TensorSource {
            name: x.name.clone(),
            dtype: x.dtype,
            shape: x.shape.clone(),
            chunks: Box::new(move |f: &mut dyn FnMut(&[u8])| x.data.chunks(5).for_each(&mut *f)),
        })
        .collect();
    // In one pass on one thread, and hashed beside the write with two.
    for threads in [1, 2] {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        let _ = std::fs::remove_file(&streamed);
        let written = pool
            .install(|| write_streamed(&streamed, &sources, meta2.clone()))
            .unwrap();
        assert_eq!(
            std::fs::read(&streamed).unwrap(),
            bytes,
            "streamed ({threads} threads) and in-memory shards are identical"
        );
        assert_eq!(
            (written.bytes, &written.data_blake3),
            (bytes.len() as u64, &data_sha),
            "{threads} threads"
        );
        assert_eq!(
            written.header_blake3,
            ShardReader::open(&streamed).unwrap().header_blake3
        );
    }
    let mut r = ShardReader::open(&p).unwrap();
    r.verify().unwrap();
    assert_eq!(r.n_rows(), 2);
    assert_eq!(r.read_f32("a").unwrap()[5], f32::INFINITY);
    assert_eq!(r.read_f32("b").unwrap(), vec![0.5, -1.0]);
    assert_eq!(r.read_u32("c").unwrap(), vec![7, 8, 9, 10, 11, 12]);
    assert_eq!(r.read_rows_raw("a", 1, 1).unwrap().len(), 12);
    assert!(
        r.read_rows_raw("a", 1, usize::MAX).is_err(),
        "row ranges are checked, not wrapped"
    );
    assert_eq!(r.metadata["k"], "v");
    assert_eq!(r.metadata[CHECKSUM_KEY], data_sha);
    assert_eq!(
        data_sha,
        blake3::hash(&bytes[r.data_start as usize..]).to_hex().as_str()
    );
    assert!(matches!(r.info("zz"), Err(ShardError::Missing { .. })));
    // Flip one data byte: the checksum catches it.
    let mut bad = bytes.clone();
    let last = bad.len() - 1;
    bad[last] ^= 1;
    std::fs::write(&p, &bad).unwrap();
    let e = ShardReader::open(&p).unwrap().verify().unwrap_err().to_string();
    assert!(e.contains("s.safetensors") && e.contains("checksum"), "{e}");
    // A format-1 shard (sha256 under data_sha256) still opens and verifies, and its
    // checksum still catches a flipped byte.
    let data = &bytes[r.data_start as usize..];
    let mut v1 = edited(&bytes, |header| {
        let meta = header["__metadata__"].as_object_mut().unwrap();
        meta.remove(CHECKSUM_KEY);
        meta.insert("format".into(), FORMAT_V1.into());
        meta.insert("data_sha256".into(), crate::fsio::hex(&Sha256::digest(data)).into());
    });
    let p1 = dir.path().join("v1.safetensors");
    std::fs::write(&p1, &v1).unwrap();
    let mut r1 = ShardReader::open(&p1).unwrap();
    r1.verify().unwrap();
    assert_eq!(r1.recorded_checksum(), crate::fsio::hex(&Sha256::digest(data)));
    assert_eq!(r1.read_u32("c").unwrap(), vec![7, 8, 9, 10, 11, 12]);
    let last = v1.len() - 1;
    v1[last] ^= 1;
    std::fs::write(&p1, &v1).unwrap();
    let e = ShardReader::open(&p1).unwrap().verify().unwrap_err().to_string();
    assert!(e.contains("v1.safetensors") && e.contains("checksum"), "{e}");
    // Truncate: the header no longer fits.
    std::fs::write(&p, &bytes[..bytes.len() - 5]).unwrap();
    let e = ShardReader::open(&p).err().unwrap().to_string();
    assert!(e.contains("corrupt shard"), "{e}");
}

/// The shard's header JSON, edited by `edit`, in front of the same data.
fn edited(bytes: &[u8], edit: impl FnOnce(&mut serde_json::Map<String, serde_json::Value>)) -> Vec<u8> {
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let mut header: serde_json::Map<String, serde_json::Value> = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    edit(&mut header);
    let mut json = serde_json::to_vec(&header).unwrap();
    while (8 + json.len()) % 8 != 0 {
        json.push(b' ');
    }
    let mut out = (json.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(&json);
    out.extend_from_slice(&bytes[8 + n..]);
    out
}

#[test]
fn verify_file_checks_the_header_rows_layout_and_data_against_the_record() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("s.safetensors");
    let (bytes, data) = encode(&ray_tensors(4), format_2());
    std::fs::write(&p, &bytes).unwrap();
    let header = ShardReader::open(&p).unwrap().header_blake3;
    let good = Expected {
        data_blake3: &data,
        header_blake3: Some(&header),
        rays: 4,
        max_hits: 2,
    };
    verify_file(&p, &good).unwrap();
    // A record of format 2 without a header hash: the structure is still checked.
    verify_file(
        &p,
        &Expected {
            header_blake3: None,
            ..good
        },
    )
    .unwrap();
    let check = |e: Result<(), ShardError>, needle: &str| {
        let e = e.unwrap_err().to_string();
        assert!(e.contains("s.safetensors") && e.contains(needle), "{needle}: {e}");
    };
    let other = blake3::hash(b"another shard").to_hex().to_string();
    check(
        verify_file(
            &p,
            &Expected {
                data_blake3: &other,
                ..good
            },
        ),
        &format!("its scene record {other}"),
    );
    check(
        verify_file(&p, &Expected { rays: 5, ..good }),
        "holds 4 rays, its scene record 5",
    );
    check(
        verify_file(&p, &Expected { max_hits: 4, ..good }),
        "tensor hit_t is F32 [4, 2]",
    );

    // A shape whose element count overflows 64 bits, with offsets [0, 0]: refused on open
    // (it wrapped to zero bytes and passed as an empty tensor).
    let huge = edited(&bytes, |h| {
        h.insert(
            "zz".into(),
            serde_json::json!({"dtype": "F32", "shape": [1u64 << 32, 1u64 << 32, 3], "data_offsets": [0, 0]}),
        );
    });
    std::fs::write(&p, &huge).unwrap();
    check(ShardReader::open(&p).map(|_| ()), "overflows");
    // One tensor with another row count than the rest.
    let short = edited(&bytes, |h| {
        let end = h["hit_t"]["data_offsets"][1].as_u64().unwrap();
        h.insert(
            "hit_t".into(),
            serde_json::json!({"dtype": "F32", "shape": [2, 4], "data_offsets": [end - 32, end]}),
        );
    });
    std::fs::write(&p, &short).unwrap();
    check(ShardReader::open(&p).map(|_| ()), "rows");
    // An edit that keeps the structure consistent (hit_t read as [8, 1]... of 4 rays is not
    // consistent, so: a metadata change) is caught by the header hash alone.
    let meta = edited(&bytes, |h| {
        h["__metadata__"]
            .as_object_mut()
            .unwrap()
            .insert("scene".into(), "other".into());
    });
    std::fs::write(&p, &meta).unwrap();
    check(verify_file(&p, &good), "header was changed");
    verify_file(
        &p,
        &Expected {
            header_blake3: None,
            ..good
        },
    )
    .unwrap();
}

/// A format-3 shard of 2 views of 3x2 pixels: cameras, metadata and K = 1 hits.
fn view_shard(edit: impl FnOnce(&mut Vec<Tensor>, &mut BTreeMap<String, String>)) -> Vec<u8> {
    use crate::geom::DVec3;
    let k = Intrinsics {
        width: 3,
        height: 2,
        fx: 2.5,
        fy: 2.0,
        cx: 1.5,
        cy: 1.25,
    };
    let poses = [
        Pose::look_at(DVec3::new(0.0, 0.3, 2.0), DVec3::ZERO, DVec3::Y),
        Pose::look_at(DVec3::new(1.7, -0.4, 0.2), DVec3::ZERO, DVec3::Y),
    ];
    let cams: Vec<f64> = poses.iter().flat_map(|p| p.rows().into_iter().flatten()).collect();
    let mut t = vec![
        Tensor::f64(VIEW_CAM2WORLD, &[2, 4, 4], &cams),
        Tensor::f32("hit_t", &[12, 1], &[1.5; 12]),
        Tensor::f16("hit_rgb", &[12, 3], &[0.25; 36]),
    ];
    let mut meta = BTreeMap::from([
        ("intrinsics".to_string(), serde_json::to_string(&k).unwrap()),
        ("views".to_string(), r#"{"first": 4, "count": 2}"#.to_string()),
    ]);
    edit(&mut t, &mut meta);
    encode(&t, meta).0
}

#[test]
fn format_3_recomputes_each_rays_pixel_origin_and_direction_from_its_views_camera() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("v3.safetensors");
    std::fs::write(&p, view_shard(|_, _| {})).unwrap();
    let mut r = ShardReader::open(&p).unwrap();
    assert_eq!((r.format(), r.n_rows()), (FORMAT_VERSION, 12));
    r.check_ray_layout(1).unwrap();
    let cams = r.cameras.clone().unwrap();
    let mut rays = RayBatch::default();
    r.read_rays(0, 12, 1, &mut rays).unwrap();
    for (i, px) in rays.pixel.iter().enumerate() {
        // View by view (numbered as in the scene), each row-major.
        assert_eq!(*px, [4 + (i / 6) as u32, (i % 3) as u32, (i % 6 / 3) as u32]);
        let ray = PixelRays::new(&cams.intrinsics, &cams.poses[i / 6]).ray(px[1], px[2]);
        assert_eq!(
            (rays.origins[i], rays.dirs[i]),
            (ray.origin.to_array(), ray.dir.to_array())
        );
    }
    assert_eq!(rays.hit_rgb, vec![[0.25; 3]; 12]);
    let e = r.read_rays(10, 3, 1, &mut rays).unwrap_err().to_string();
    assert!(e.contains("10..13 of 12"), "{e}");

    // Cameras that do not fit the rays or the metadata, or cannot be cameras, are refused on
    // open, naming the file and what is wrong.
    let refused = |bytes: Vec<u8>, needle: &str| {
        std::fs::write(&p, bytes).unwrap();
        let e = ShardReader::open(&p).err().expect(needle).to_string();
        assert!(e.contains("v3.safetensors") && e.contains(needle), "{needle}: {e}");
    };
    refused(
        view_shard(|_, m| {
            m.insert("views".into(), r#"{"first": 4, "count": 3}"#.into());
        }),
        "F64 [3, 4, 4] for its 3 views",
    );
    refused(
        view_shard(|t, _| {
            t[1] = Tensor::f32("hit_t", &[10, 1], &[1.5; 10]);
            t[2] = Tensor::f16("hit_rgb", &[10, 3], &[0.25; 30]);
        }),
        "10 rays, but 2 views of 3x2 pixels",
    );
    refused(
        view_shard(|t, _| {
            let mut m = vec![0.0; 32];
            m[0] = f64::NAN;
            t[0] = Tensor::f64(VIEW_CAM2WORLD, &[2, 4, 4], &m);
        }),
        "view 0's camera: matrix has non-finite entries",
    );
    refused(
        view_shard(|_, m| {
            m.insert(
                "intrinsics".into(),
                r#"{"width": 0, "height": 2, "fx": 1, "fy": 1, "cx": 0, "cy": 0}"#.into(),
            );
        }),
        "metadata intrinsics",
    );
    refused(
        view_shard(|_, m| {
            m.remove("views");
        }),
        "format 3 needs metadata views",
    );
    refused(
        view_shard(|_, m| {
            m.insert("views".into(), format!(r#"{{"first": {}, "count": 2}}"#, u32::MAX));
        }),
        "pass the largest view index",
    );
    refused(
        view_shard(|_, m| {
            m.insert("format".into(), FORMAT_V2.into());
        }),
        "per-view tensors are format 3's",
    );
    // A format-3 file without cameras opens (the surface samples are one) but holds no rays.
    std::fs::write(&p, view_shard(|t, _| drop(t.remove(0)))).unwrap();
    let e = ShardReader::open(&p)
        .unwrap()
        .check_ray_layout(1)
        .unwrap_err()
        .to_string();
    assert!(e.contains("no tensor named view_cam2world"), "{e}");
}
