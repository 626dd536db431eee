//! Inputs that would take a node or a tool without bound are refused with their reason:
//! a bag whose chunks decompress to gigabytes.

mod common;

use std::io::Write;

/// An MCAP record: opcode, length, content.
fn record(out: &mut Vec<u8>, opcode: u8, content: &[u8]) {
    out.push(opcode);
    out.extend_from_slice(&(content.len() as u64).to_le_bytes());
    out.extend_from_slice(content);
}

fn string(out: &mut Vec<u8>, s: &str) {
    out.extend_from_slice(&(s.len() as u32).to_le_bytes());
    out.extend_from_slice(s.as_bytes());
}

/// A bag of `chunks` zstd chunks, each one `/platoon/state` message of `message_bytes` zero
/// bytes: a few hundred kilobytes on disk. Written as the MCAP specification lays it out,
/// since no writer makes such a file from data it does not hold.
fn bomb(path: &std::path::Path, chunks: usize, message_bytes: u64) {
    const MAGIC: &[u8] = b"\x89MCAP0\r\n";
    let mut file = MAGIC.to_vec();
    let mut header = Vec::new();
    string(&mut header, "ros2");
    string(&mut header, "bomb");
    record(&mut file, 0x01, &header);
    let mut schema = 1u16.to_le_bytes().to_vec();
    string(&mut schema, "platoon_msgs/msg/PlatoonState");
    string(&mut schema, "ros2msg");
    string(&mut schema, platoon_msgs::definition_of("platoon_msgs/msg/PlatoonState").unwrap());
    record(&mut file, 0x03, &schema);
    let mut channel = [1u16.to_le_bytes(), 1u16.to_le_bytes()].concat();
    string(&mut channel, "/platoon/state");
    string(&mut channel, "cdr");
    channel.extend_from_slice(&0u32.to_le_bytes());
    record(&mut file, 0x04, &channel);
    for _ in 0..chunks {
        // The chunk's records: one message record, its data zeros.
        let message_len = 2 + 4 + 8 + 8 + message_bytes;
        let mut head = vec![0x05];
        head.extend_from_slice(&message_len.to_le_bytes());
        head.extend_from_slice(&1u16.to_le_bytes());
        head.extend_from_slice(&[0; 4 + 8 + 8]);
        let mut encoder = zstd::Encoder::new(Vec::new(), 1).unwrap();
        encoder.write_all(&head).unwrap();
        let zeros = vec![0u8; 1 << 20];
        let mut left = message_bytes;
        while left > 0 {
            let n = left.min(zeros.len() as u64) as usize;
            encoder.write_all(&zeros[..n]).unwrap();
            left -= n as u64;
        }
        let compressed = encoder.finish().unwrap();
        let mut chunk = [0u64.to_le_bytes(), 0u64.to_le_bytes(), (head.len() as u64 + message_bytes).to_le_bytes()].concat();
        chunk.extend_from_slice(&0u32.to_le_bytes());
        string(&mut chunk, "zstd");
        chunk.extend_from_slice(&(compressed.len() as u64).to_le_bytes());
        chunk.extend_from_slice(&compressed);
        record(&mut file, 0x06, &chunk);
    }
    record(&mut file, 0x0f, &0u32.to_le_bytes());
    record(&mut file, 0x02, &[0; 8 + 8 + 4]);
    file.extend_from_slice(MAGIC);
    std::fs::write(path, file).unwrap();
}

#[test]
fn a_bag_whose_chunks_decompress_to_gigabytes_is_refused_by_every_tool_in_little_memory() {
    let dir = common::scratch("bounded_bomb");
    // One chunk of 1.5 GiB, and nine of 250 MiB each (2.2 GiB together): before, every tool
    // took several gigabytes of memory and seconds reading such a bag.
    let (one, many) = (dir.join("one.mcap"), dir.join("many.mcap"));
    bomb(&one, 1, 3 << 29);
    bomb(&many, 9, 250 << 20);
    for (bag, what) in [(&one, "chunk 0 would hold"), (&many, "chunks 0..=8 would hold")] {
        let size = std::fs::metadata(bag).unwrap().len();
        assert!(size < 1 << 20, "{}: {size} bytes", bag.display());
        // Scratch paths have no spaces: the tool's arguments split on them.
        let bag = bag.display();
        // Address space limited to 1 GiB: a tool that decompressed the chunk would fail to
        // allocate instead of saying why it refuses.
        let script = format!(
            r#"ulimit -v 1048576
for tool in "info {bag}" "eval {bag}" "plot {bag} --out {out}" "play {bag} --wait-for-subscribers 0"; do
  "$BIN/platoon" bag $tool > /dev/null 2> "$DIR/err"
  echo "exit $? $(grep -o "chunk[^:]* would hold [0-9]* bytes uncompressed, above the limit of [0-9]* bytes" "$DIR/err" | head -1)"
done"#,
            out = dir.join("figs").display()
        );
        let out = common::isolated_script(114, &format!("DIR={}\n{script}", common::quote(dir.to_str().unwrap())));
        let report = String::from_utf8_lossy(&out.stdout);
        let lines: Vec<&str> = report.lines().collect();
        assert_eq!(lines.len(), 4, "{report}\n{}", String::from_utf8_lossy(&out.stderr));
        for line in lines {
            assert!(line.starts_with("exit 1 ") && line.contains(what) && line.contains("above the limit of"), "{line}");
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}
