//! Tests of `shard.rs`.

use super::*;

/// The ray tensors of a shard of `n` rays with K = 2, in the format's layout.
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
    let (bytes, data) = encode(&ray_tensors(4), BTreeMap::new());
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
