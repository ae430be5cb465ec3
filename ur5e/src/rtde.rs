//! The UR Real-Time Data Exchange protocol (TCP port 30004, protocol version 2) as a pure
//! codec: package framing, the packages each side sends, and data packages encoded by a
//! recipe's types. Both the RTDE driver (client) and the simulated UR5e's RTDE server
//! use it, so they speak exactly the same bytes.
//!
//! Wire format (big-endian): `u16 size` (including this 3-byte header), `u8 type`, then
//! the payload. The same type byte carries a different payload in each direction (a
//! setup request names variables, its reply gives a recipe id and types), so decoding
//! takes the direction. No crate implements RTDE in Rust with a server side, hence this
//! module; it follows Universal Robots' RTDE guide and their reference client.

/// Protocol version this codec speaks.
pub const PROTOCOL_VERSION: u16 = 2;
/// Largest package accepted, bytes (the controller's own limit is 4 KB).
pub const MAX_PACKAGE: usize = 4096;

pub const REQUEST_PROTOCOL_VERSION: u8 = b'V';
pub const GET_URCONTROL_VERSION: u8 = b'v';
pub const TEXT_MESSAGE: u8 = b'M';
pub const DATA_PACKAGE: u8 = b'U';
pub const SETUP_OUTPUTS: u8 = b'O';
pub const SETUP_INPUTS: u8 = b'I';
pub const START: u8 = b'S';
pub const PAUSE: u8 = b'P';

/// Which side sent a package.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Direction {
    /// From the client (the follower's driver) to the controller.
    ToController,
    /// From the controller (or the simulator) to the client.
    FromController,
}

/// One RTDE package.
#[derive(Debug, Clone, PartialEq)]
pub enum Package {
    RequestProtocolVersion {
        version: u16,
    },
    ProtocolVersionAccepted {
        accepted: bool,
    },
    GetUrControlVersion,
    UrControlVersion {
        major: u32,
        minor: u32,
        bugfix: u32,
        build: u32,
    },
    /// Text message (version 2 layout): message, source, warning level.
    TextMessage {
        message: String,
        source: String,
        level: u8,
    },
    SetupOutputs {
        frequency_hz: f64,
        variables: Vec<String>,
    },
    SetupInputs {
        variables: Vec<String>,
    },
    /// Reply to either setup: the recipe id (0 when refused) and one type per variable
    /// (`NOT_FOUND` or `IN_USE` for those that cannot be served).
    SetupReply {
        recipe_id: u8,
        types: Vec<String>,
    },
    Start,
    Pause,
    /// Reply to start or pause.
    Accepted {
        accepted: bool,
    },
    Data {
        recipe_id: u8,
        payload: Vec<u8>,
    },
}

/// Why bytes are not a valid package.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RtdeError {
    #[error("package size {0} is outside 3..={MAX_PACKAGE}")]
    Size(usize),
    #[error("package type {0:#04x} ({1}) is not one this side receives")]
    UnknownType(u8, char),
    #[error("package {kind} is truncated or too long: payload of {len} bytes")]
    Payload { kind: char, len: usize },
    #[error("text in package {0} is not UTF-8")]
    Text(char),
    #[error("recipe type {0:?} is unknown")]
    UnknownDataType(String),
    #[error("data package has {got} bytes, recipe needs {needed}")]
    DataLength { got: usize, needed: usize },
    #[error("{values} values for a recipe of {types}")]
    ValueCount { types: usize, values: usize },
    #[error("value {index} does not match recipe type {expected:?}")]
    ValueType { index: usize, expected: DataType },
}

impl Package {
    /// The full package bytes, header included.
    pub fn encode(&self) -> Vec<u8> {
        let (kind, payload): (u8, Vec<u8>) = match self {
            Package::RequestProtocolVersion { version } => (REQUEST_PROTOCOL_VERSION, version.to_be_bytes().to_vec()),
            Package::ProtocolVersionAccepted { accepted } => (REQUEST_PROTOCOL_VERSION, vec![*accepted as u8]),
            Package::GetUrControlVersion => (GET_URCONTROL_VERSION, Vec::new()),
            Package::UrControlVersion { major, minor, bugfix, build } => {
                (GET_URCONTROL_VERSION, [major, minor, bugfix, build].iter().flat_map(|v| v.to_be_bytes()).collect())
            }
            Package::TextMessage { message, source, level } => {
                let mut p = Vec::new();
                for text in [message, source] {
                    let bytes = &text.as_bytes()[..text.len().min(255)];
                    p.push(bytes.len() as u8);
                    p.extend_from_slice(bytes);
                }
                p.push(*level);
                (TEXT_MESSAGE, p)
            }
            Package::SetupOutputs { frequency_hz, variables } => {
                let mut p = frequency_hz.to_be_bytes().to_vec();
                p.extend_from_slice(variables.join(",").as_bytes());
                (SETUP_OUTPUTS, p)
            }
            Package::SetupInputs { variables } => (SETUP_INPUTS, variables.join(",").into_bytes()),
            Package::SetupReply { recipe_id, types } => {
                let mut p = vec![*recipe_id];
                p.extend_from_slice(types.join(",").as_bytes());
                // The kind byte of a reply is the request's; the caller picks it with
                // `encode_setup_reply`. Outputs is the common case.
                (SETUP_OUTPUTS, p)
            }
            Package::Start => (START, Vec::new()),
            Package::Pause => (PAUSE, Vec::new()),
            Package::Accepted { accepted } => (START, vec![*accepted as u8]),
            Package::Data { recipe_id, payload } => {
                let mut p = vec![*recipe_id];
                p.extend_from_slice(payload);
                (DATA_PACKAGE, p)
            }
        };
        frame(kind, &payload)
    }

    /// A setup or start/pause reply under the request's type byte.
    pub fn encode_reply_to(&self, request_kind: u8) -> Vec<u8> {
        let mut bytes = self.encode();
        bytes[2] = request_kind;
        bytes
    }

    /// Decodes one whole package sent in `direction`.
    pub fn decode(bytes: &[u8], direction: Direction) -> Result<Self, RtdeError> {
        if bytes.len() < 3 || bytes.len() > MAX_PACKAGE {
            return Err(RtdeError::Size(bytes.len()));
        }
        let size = u16::from_be_bytes([bytes[0], bytes[1]]) as usize;
        if size != bytes.len() {
            return Err(RtdeError::Size(size));
        }
        let kind = bytes[2];
        let p = &bytes[3..];
        let bad = || RtdeError::Payload { kind: kind as char, len: p.len() };
        let text = |b: &[u8]| String::from_utf8(b.to_vec()).map_err(|_| RtdeError::Text(kind as char));
        let list = |b: &[u8]| -> Result<Vec<String>, RtdeError> {
            let s = text(b)?;
            // ur_rtde ends its variable list with a comma; the controller ignores it.
            let s = s.strip_suffix(',').unwrap_or(&s);
            Ok(if s.is_empty() { Vec::new() } else { s.split(',').map(str::to_string).collect() })
        };
        use Direction::*;
        Ok(match (kind, direction) {
            (REQUEST_PROTOCOL_VERSION, ToController) => {
                let v: [u8; 2] = p.try_into().map_err(|_| bad())?;
                Package::RequestProtocolVersion { version: u16::from_be_bytes(v) }
            }
            (REQUEST_PROTOCOL_VERSION, FromController) => match p {
                [b] => Package::ProtocolVersionAccepted { accepted: *b != 0 },
                _ => return Err(bad()),
            },
            (GET_URCONTROL_VERSION, ToController) if p.is_empty() => Package::GetUrControlVersion,
            (GET_URCONTROL_VERSION, FromController) => {
                if p.len() != 16 {
                    return Err(bad());
                }
                let at = |i: usize| u32::from_be_bytes(p[4 * i..4 * i + 4].try_into().expect("4 bytes"));
                Package::UrControlVersion { major: at(0), minor: at(1), bugfix: at(2), build: at(3) }
            }
            (TEXT_MESSAGE, _) => {
                let m = *p.first().ok_or_else(bad)? as usize;
                let message = text(p.get(1..1 + m).ok_or_else(bad)?)?;
                let s = *p.get(1 + m).ok_or_else(bad)? as usize;
                let source = text(p.get(2 + m..2 + m + s).ok_or_else(bad)?)?;
                if p.len() != 3 + m + s {
                    return Err(bad());
                }
                Package::TextMessage { message, source, level: p[2 + m + s] }
            }
            (SETUP_OUTPUTS, ToController) => {
                let f: [u8; 8] = p.get(..8).ok_or_else(bad)?.try_into().expect("8 bytes");
                Package::SetupOutputs { frequency_hz: f64::from_be_bytes(f), variables: list(&p[8..])? }
            }
            (SETUP_INPUTS, ToController) => Package::SetupInputs { variables: list(p)? },
            (SETUP_OUTPUTS | SETUP_INPUTS, FromController) => {
                let (&recipe_id, rest) = p.split_first().ok_or_else(bad)?;
                Package::SetupReply { recipe_id, types: list(rest)? }
            }
            (START, ToController) if p.is_empty() => Package::Start,
            (PAUSE, ToController) if p.is_empty() => Package::Pause,
            (START | PAUSE, FromController) => match p {
                [b] => Package::Accepted { accepted: *b != 0 },
                _ => return Err(bad()),
            },
            (DATA_PACKAGE, _) => {
                let (&recipe_id, rest) = p.split_first().ok_or_else(bad)?;
                Package::Data { recipe_id, payload: rest.to_vec() }
            }
            (GET_URCONTROL_VERSION | START | PAUSE, ToController) => return Err(bad()),
            (other, _) => return Err(RtdeError::UnknownType(other, other as char)),
        })
    }
}

fn frame(kind: u8, payload: &[u8]) -> Vec<u8> {
    let size = (payload.len() + 3) as u16;
    let mut out = Vec::with_capacity(payload.len() + 3);
    out.extend_from_slice(&size.to_be_bytes());
    out.push(kind);
    out.extend_from_slice(payload);
    out
}

/// The size of the package whose first two bytes are `header` (for reading a stream).
pub fn package_size(header: [u8; 2]) -> Result<usize, RtdeError> {
    let size = u16::from_be_bytes(header) as usize;
    if !(3..=MAX_PACKAGE).contains(&size) {
        return Err(RtdeError::Size(size));
    }
    Ok(size)
}

/// The RTDE data types a recipe names.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DataType {
    Bool,
    Uint8,
    Uint32,
    Uint64,
    Int32,
    Double,
    Vector3d,
    Vector6d,
    Vector6Int32,
    Vector6Uint32,
}

impl DataType {
    pub fn parse(name: &str) -> Result<Self, RtdeError> {
        Ok(match name {
            "BOOL" => DataType::Bool,
            "UINT8" => DataType::Uint8,
            "UINT32" => DataType::Uint32,
            "UINT64" => DataType::Uint64,
            "INT32" => DataType::Int32,
            "DOUBLE" => DataType::Double,
            "VECTOR3D" => DataType::Vector3d,
            "VECTOR6D" => DataType::Vector6d,
            "VECTOR6INT32" => DataType::Vector6Int32,
            "VECTOR6UINT32" => DataType::Vector6Uint32,
            other => return Err(RtdeError::UnknownDataType(other.to_string())),
        })
    }

    pub fn name(self) -> &'static str {
        match self {
            DataType::Bool => "BOOL",
            DataType::Uint8 => "UINT8",
            DataType::Uint32 => "UINT32",
            DataType::Uint64 => "UINT64",
            DataType::Int32 => "INT32",
            DataType::Double => "DOUBLE",
            DataType::Vector3d => "VECTOR3D",
            DataType::Vector6d => "VECTOR6D",
            DataType::Vector6Int32 => "VECTOR6INT32",
            DataType::Vector6Uint32 => "VECTOR6UINT32",
        }
    }

    /// Bytes on the wire.
    pub fn size(self) -> usize {
        match self {
            DataType::Bool | DataType::Uint8 => 1,
            DataType::Uint32 | DataType::Int32 => 4,
            DataType::Uint64 | DataType::Double => 8,
            DataType::Vector3d => 24,
            DataType::Vector6d => 48,
            DataType::Vector6Int32 | DataType::Vector6Uint32 => 24,
        }
    }
}

/// One value of a data package.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Value {
    Bool(bool),
    Uint8(u8),
    Uint32(u32),
    Uint64(u64),
    Int32(i32),
    Double(f64),
    Vector3d([f64; 3]),
    Vector6d([f64; 6]),
    Vector6Int32([i32; 6]),
    Vector6Uint32([u32; 6]),
}

/// Appends `values`, which must match `types` one to one, to `out` (a data payload).
pub fn encode_values(types: &[DataType], values: &[Value], out: &mut Vec<u8>) -> Result<(), RtdeError> {
    if types.len() != values.len() {
        return Err(RtdeError::ValueCount { types: types.len(), values: values.len() });
    }
    for (index, (t, v)) in types.iter().zip(values).enumerate() {
        match (t, v) {
            (DataType::Bool, Value::Bool(b)) => out.push(*b as u8),
            (DataType::Uint8, Value::Uint8(x)) => out.push(*x),
            (DataType::Uint32, Value::Uint32(x)) => out.extend_from_slice(&x.to_be_bytes()),
            (DataType::Uint64, Value::Uint64(x)) => out.extend_from_slice(&x.to_be_bytes()),
            (DataType::Int32, Value::Int32(x)) => out.extend_from_slice(&x.to_be_bytes()),
            (DataType::Double, Value::Double(x)) => out.extend_from_slice(&x.to_be_bytes()),
            (DataType::Vector3d, Value::Vector3d(x)) => x.iter().for_each(|v| out.extend_from_slice(&v.to_be_bytes())),
            (DataType::Vector6d, Value::Vector6d(x)) => x.iter().for_each(|v| out.extend_from_slice(&v.to_be_bytes())),
            (DataType::Vector6Int32, Value::Vector6Int32(x)) => {
                x.iter().for_each(|v| out.extend_from_slice(&v.to_be_bytes()))
            }
            (DataType::Vector6Uint32, Value::Vector6Uint32(x)) => {
                x.iter().for_each(|v| out.extend_from_slice(&v.to_be_bytes()))
            }
            _ => return Err(RtdeError::ValueType { index, expected: *t }),
        }
    }
    Ok(())
}

/// The values of a data payload for a recipe's `types`, into `out`.
pub fn decode_values(types: &[DataType], payload: &[u8], out: &mut Vec<Value>) -> Result<(), RtdeError> {
    let needed: usize = types.iter().map(|t| t.size()).sum();
    if payload.len() != needed {
        return Err(RtdeError::DataLength { got: payload.len(), needed });
    }
    let mut at = 0;
    let mut take = |n: usize| {
        let s = &payload[at..at + n];
        at += n;
        s
    };
    let f64s = |s: &[u8]| -> Vec<f64> { s.chunks(8).map(|c| f64::from_be_bytes(c.try_into().expect("8"))).collect() };
    out.clear();
    for t in types {
        let s = take(t.size());
        out.push(match t {
            DataType::Bool => Value::Bool(s[0] != 0),
            DataType::Uint8 => Value::Uint8(s[0]),
            DataType::Uint32 => Value::Uint32(u32::from_be_bytes(s.try_into().expect("4"))),
            DataType::Uint64 => Value::Uint64(u64::from_be_bytes(s.try_into().expect("8"))),
            DataType::Int32 => Value::Int32(i32::from_be_bytes(s.try_into().expect("4"))),
            DataType::Double => Value::Double(f64::from_be_bytes(s.try_into().expect("8"))),
            DataType::Vector3d => Value::Vector3d(f64s(s).try_into().expect("3")),
            DataType::Vector6d => Value::Vector6d(f64s(s).try_into().expect("6")),
            DataType::Vector6Int32 => Value::Vector6Int32(std::array::from_fn(|i| {
                i32::from_be_bytes(s[4 * i..4 * i + 4].try_into().expect("4"))
            })),
            DataType::Vector6Uint32 => Value::Vector6Uint32(std::array::from_fn(|i| {
                u32::from_be_bytes(s[4 * i..4 * i + 4].try_into().expect("4"))
            })),
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use Direction::*;

    #[test]
    fn a_trailing_comma_in_a_variable_list_is_ignored_as_the_controller_does() {
        let mut bytes = Package::SetupInputs { variables: vec!["input_int_register_24".into()] }.encode();
        bytes.push(b',');
        bytes[1] += 1;
        let decoded = Package::decode(&bytes, ToController).unwrap();
        assert_eq!(decoded, Package::SetupInputs { variables: vec!["input_int_register_24".into()] });
    }

    #[test]
    fn a_version_request_is_the_five_bytes_every_client_sends() {
        let bytes = Package::RequestProtocolVersion { version: 2 }.encode();
        assert_eq!(bytes, [0x00, 0x05, b'V', 0x00, 0x02]);
        assert_eq!(Package::decode(&bytes, ToController).unwrap(), Package::RequestProtocolVersion { version: 2 });
        let reply = Package::ProtocolVersionAccepted { accepted: true }.encode();
        assert_eq!(reply, [0x00, 0x04, b'V', 0x01]);
        assert_eq!(
            Package::decode(&reply, FromController).unwrap(),
            Package::ProtocolVersionAccepted { accepted: true }
        );
    }

    #[test]
    fn every_package_survives_a_round_trip_in_its_direction() {
        let to_controller = [
            Package::GetUrControlVersion,
            Package::SetupOutputs { frequency_hz: 500.0, variables: vec!["actual_q".into(), "actual_TCP_pose".into()] },
            Package::SetupInputs { variables: vec!["input_double_register_24".into()] },
            Package::Start,
            Package::Pause,
            Package::TextMessage { message: "hello".into(), source: "follower".into(), level: 1 },
            Package::Data { recipe_id: 1, payload: vec![1, 2, 3] },
        ];
        for p in to_controller {
            assert_eq!(Package::decode(&p.encode(), ToController).unwrap(), p);
        }
        let from_controller = [
            Package::UrControlVersion { major: 5, minor: 15, bugfix: 2, build: 123 },
            Package::SetupReply { recipe_id: 1, types: vec!["VECTOR6D".into(), "NOT_FOUND".into()] },
            Package::Accepted { accepted: true },
            Package::TextMessage { message: "stopped".into(), source: "sim".into(), level: 2 },
            Package::Data { recipe_id: 1, payload: vec![0; 48] },
        ];
        for p in from_controller {
            assert_eq!(Package::decode(&p.encode(), FromController).unwrap(), p);
        }
        let inputs_reply =
            Package::SetupReply { recipe_id: 2, types: vec!["DOUBLE".into()] }.encode_reply_to(SETUP_INPUTS);
        assert_eq!(inputs_reply[2], b'I');
        assert!(matches!(
            Package::decode(&inputs_reply, FromController).unwrap(),
            Package::SetupReply { recipe_id: 2, .. }
        ));
    }

    #[test]
    fn bad_packages_are_refused_with_what_was_wrong() {
        assert_eq!(Package::decode(&[0, 2], ToController), Err(RtdeError::Size(2)));
        assert_eq!(Package::decode(&[0, 9, b'V', 0, 2], ToController), Err(RtdeError::Size(9)));
        assert!(matches!(Package::decode(&[0, 4, b'V', 2], ToController), Err(RtdeError::Payload { kind: 'V', .. })));
        assert!(matches!(Package::decode(&[0, 3, b'X'], ToController), Err(RtdeError::UnknownType(b'X', 'X'))));
        assert!(matches!(Package::decode(&[0, 5, b'M', 9, b'a'], FromController), Err(RtdeError::Payload { .. })));
        assert_eq!(package_size([0, 2]), Err(RtdeError::Size(2)));
        assert_eq!(package_size([0x10, 0x01]), Err(RtdeError::Size(4097)));
    }

    #[test]
    fn data_values_round_trip_by_recipe_and_mismatches_are_named() {
        let types: Vec<DataType> =
            "VECTOR6D,VECTOR6D,INT32,UINT32,DOUBLE,BOOL,UINT64,VECTOR3D,VECTOR6INT32,VECTOR6UINT32,UINT8"
                .split(',')
                .map(|t| DataType::parse(t).unwrap())
                .collect();
        let values = [
            Value::Vector6d([0.1, -1.2, 1.5, -1.9, -1.57, 0.4]),
            Value::Vector6d([0.4, 0.1, 0.3, 0.0, 3.1, 0.0]),
            Value::Int32(7),
            Value::Uint32(1),
            Value::Double(0.25),
            Value::Bool(true),
            Value::Uint64(u64::MAX),
            Value::Vector3d([1.0, 2.0, 3.0]),
            Value::Vector6Int32([-1, 2, -3, 4, -5, 6]),
            Value::Vector6Uint32([1, 2, 3, 4, 5, 6]),
            Value::Uint8(9),
        ];
        let mut payload = Vec::new();
        encode_values(&types, &values, &mut payload).unwrap();
        assert_eq!(payload.len(), types.iter().map(|t| t.size()).sum::<usize>());
        let mut back = Vec::new();
        decode_values(&types, &payload, &mut back).unwrap();
        assert_eq!(back, values);
        assert_eq!(
            decode_values(&types, &payload[1..], &mut back),
            Err(RtdeError::DataLength { got: payload.len() - 1, needed: payload.len() })
        );
        assert_eq!(
            encode_values(&[DataType::Double], &[Value::Bool(true)], &mut payload),
            Err(RtdeError::ValueType { index: 0, expected: DataType::Double })
        );
        assert_eq!(
            encode_values(&types, &values[..2], &mut payload),
            Err(RtdeError::ValueCount { types: 11, values: 2 })
        );
        assert_eq!(DataType::parse("FLOAT"), Err(RtdeError::UnknownDataType("FLOAT".into())));
        assert!(types.iter().all(|t| DataType::parse(t.name()) == Ok(*t)));
    }
}
