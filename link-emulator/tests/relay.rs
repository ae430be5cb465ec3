//! The relays with real sockets: bytes arrive whole and in order through loss, never
//! before their delay, not during a partition, and the report counts what happened.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream, UdpSocket};
use std::time::{Duration, Instant};

use link_emulator::{Emulator, LinkProfile, LinkSpec, Transport};

fn any() -> SocketAddr {
    "127.0.0.1:0".parse().unwrap()
}

/// A TCP server that echoes every connection's bytes back.
fn tcp_echo() -> SocketAddr {
    let listener = TcpListener::bind(any()).unwrap();
    let addr = listener.local_addr().unwrap();
    std::thread::spawn(move || {
        for stream in listener.incoming().take(8) {
            let Ok(mut stream) = stream else { continue };
            std::thread::spawn(move || {
                let mut buf = [0u8; 8192];
                while let Ok(n) = stream.read(&mut buf) {
                    if n == 0 || stream.write_all(&buf[..n]).is_err() {
                        break;
                    }
                }
            });
        }
    });
    addr
}

fn spec(transport: Transport, upstream: SocketAddr, forward: LinkProfile, backward: LinkProfile) -> LinkSpec {
    LinkSpec { name: "wan".into(), transport, listen: any(), upstream, forward, backward }
}

#[test]
fn tcp_round_trips_take_both_delays_and_lossy_streams_arrive_whole() {
    let echo = tcp_echo();
    let lossy = LinkProfile { delay_ms: 30.0, jitter_ms: 5.0, loss: 0.2, min_rto_ms: 20.0, ..Default::default() };
    let emulator = Emulator::start(&[spec(Transport::Tcp, echo, lossy.clone(), lossy)], 11).unwrap();
    let mut client = TcpStream::connect(emulator.listen_addr(0)).unwrap();
    client.set_read_timeout(Some(Duration::from_secs(20))).unwrap();

    let sent = Instant::now();
    client.write_all(b"ping").unwrap();
    let mut pong = [0u8; 4];
    client.read_exact(&mut pong).unwrap();
    assert_eq!(&pong, b"ping");
    // Two one-way delays of 30 ms, less at most 5 ms of jitter each.
    assert!(sent.elapsed() >= Duration::from_millis(50), "{:?}", sent.elapsed());

    // 200 kB of patterned bytes through 20 % segment loss: whole and in order.
    let data: Vec<u8> = (0..200_000u32).map(|i| (i.wrapping_mul(2_654_435_761) >> 24) as u8).collect();
    let writer = {
        let mut client = client.try_clone().unwrap();
        let data = data.clone();
        std::thread::spawn(move || client.write_all(&data).unwrap())
    };
    let mut back = vec![0u8; data.len()];
    client.read_exact(&mut back).unwrap();
    writer.join().unwrap();
    assert!(back == data, "the stream arrived whole and in order");

    let report = emulator.stop();
    let link = &report.links[0];
    assert_eq!(link.connections, 1);
    assert!(link.forward.retransmissions > 0 && link.backward.retransmissions > 0, "{link:?}");
    assert_eq!(link.forward.bytes, 200_004);
    assert!(link.forward.delay_max_ms >= 30.0);
}

#[test]
fn a_partition_holds_tcp_until_it_heals_and_is_reported() {
    let echo = tcp_echo();
    let emulator =
        Emulator::start(&[spec(Transport::Tcp, echo, LinkProfile::default(), LinkProfile::default())], 1).unwrap();
    let mut client = TcpStream::connect(emulator.listen_addr(0)).unwrap();
    client.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    let cut = emulator.partition(Duration::ZERO, Duration::from_millis(400));
    let sent = emulator.elapsed();
    client.write_all(b"during").unwrap();
    let mut back = [0u8; 6];
    client.read_exact(&mut back).unwrap();
    assert_eq!(&back, b"during");
    assert!(emulator.elapsed() >= cut.end(), "delivered at {:?}, the cut ended at {:?}", emulator.elapsed(), cut.end());
    assert!(sent < cut.end());
    let report = emulator.stop();
    assert_eq!(report.runtime_partitions, vec![cut]);
    assert!(report.links[0].forward.held_by_partition >= 1);
}

#[test]
fn udp_datagrams_are_delayed_lost_and_counted() {
    let server = UdpSocket::bind(any()).unwrap();
    let upstream = server.local_addr().unwrap();
    server.set_read_timeout(Some(Duration::from_millis(200))).unwrap();
    std::thread::spawn(move || {
        let mut buf = [0u8; 1500];
        // Echo until the test stops sending (bounded by the read timeout).
        while let Ok((n, from)) = server.recv_from(&mut buf) {
            let _ = server.send_to(&buf[..n], from);
        }
    });
    let forward = LinkProfile { delay_ms: 10.0, loss: 0.3, ..Default::default() };
    let emulator =
        Emulator::start(&[spec(Transport::Udp, upstream, forward, LinkProfile::delayed(10.0, 0.0))], 5).unwrap();
    let client = UdpSocket::bind(any()).unwrap();
    client.connect(emulator.listen_addr(0)).unwrap();
    client.set_read_timeout(Some(Duration::from_millis(500))).unwrap();

    let sent = Instant::now();
    let mut echoed = 0;
    for i in 0..200u32 {
        client.send(&i.to_le_bytes()).unwrap();
        std::thread::sleep(Duration::from_millis(1));
    }
    let mut buf = [0u8; 16];
    while client.recv(&mut buf).is_ok() {
        echoed += 1;
    }
    assert!(sent.elapsed() >= Duration::from_millis(20));
    let report = emulator.stop();
    let link = &report.links[0];
    assert_eq!(link.forward.packets, 200);
    assert_eq!(link.forward.lost + link.forward.delivered, 200);
    assert!((30..90).contains(&link.forward.lost), "{link:?}");
    assert_eq!(echoed, link.forward.delivered, "every delivered datagram came back (the way back is clean)");
}
