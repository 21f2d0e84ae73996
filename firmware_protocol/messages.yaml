# Machine-readable message table of firmware_protocol/PROTOCOL.md (tests check the codec against it).
protocol: helix inkjet driver link
version: '1.2'   # 1.2 changes no byte layout (PROTOCOL.md 3, idle STATUS period; HELLO version_minor asks for it)
byte_order: little
frame:
  sync:
  - '0xA5'
  - '0x5A'
  header:
  - name: sync0
    type: u8
    offset: 0
    value: '0xA5'
  - name: sync1
    type: u8
    offset: 1
    value: '0x5A'
  - name: type
    type: u8
    offset: 2
  - name: flags
    type: u8
    offset: 3
    doc: bit0 SEQUENCED (1 for Configure, LineBlock, StopAt, TileBegin, TileData, TileEnd, else 0); bits 1-7 zero; any
      other value is a bad message in both directions (not reserved-and-ignored); bit0 decides whether a bad message is
      sequence-checked and acked
  - name: seq
    type: u16
    offset: 4
    doc: sequenced frames only; 0 on the others (ignored by the receiver, not an error); the driver expects 0 at power-up
  - name: ack
    type: u16
    offset: 6
    doc: 'driver->host: next expected seq (cumulative ack); host->driver: Heartbeat (1.1) = the host''s next seq (tail-loss
      probe, 0 = no probe), every other host frame 0 (ignored)'
  - name: len
    type: u16
    offset: 8
    max: 16384
  - name: hcrc
    type: u16
    offset: 10
    doc: crc32(frame[2:10]) & 0xFFFF
  payload_offset: 12
  receiver: 'candidate at A5 5A: hcrc wrong -> header_errors; else len > max -> too_long; else crc wrong -> crc_errors;
    a rejected candidate drops its A5 (skipped += 1) and the search restarts at the next byte; bytes before a candidate
    count as skipped'
  counters:
    frames: frames taken (hcrc, len and crc right), bad messages included
    bytes: every byte fed, also those held waiting for the rest of a frame (fed, not consumed); bytes = taken frame
      lengths + skipped + held
    skipped: bytes thrown away (before a candidate, the A5 of each rejected candidate)
    header_errors: candidates rejected by hcrc
    too_long: candidates with a right hcrc and len > max_payload
    crc_errors: candidates with a right header and a wrong crc
    bad_messages: taken frames that are bad messages (unknown type, wrong flags, wrong length, non-zero reserved
      host->driver field, 28-byte Configure with codec 1 and tile 0)
  reserved: host->driver reserved payload fields must be 0 (else Error BAD_MESSAGE, not executed); the host ignores
    reserved payload fields and bits of driver frames; header flags bits 1-7 are not reserved (a bad message both ways)
  trailer:
    name: crc
    type: u32
    doc: crc32(frame[2:12+len]), zlib/IEEE 802.3
constants:
  MAX_PAYLOAD: 16384
  NO_LINE: -2147483648
  CODEC_DRLE: 1
  BLOCK_HEADER_LEN: 12
  CODEC_TILE: 2
  TILE_DATA_HEADER_LEN: 8
states:
  IDLE: 0
  ACTIVE: 1
  STOPPED: 2
  DONE: 3
  UNDERRUN: 4
  HOST_LOST: 5
  ABORTED: 6
faults:
  UNDERRUN: '0x0001'
  HOST_LOST: '0x0002'
  OVERRUN: '0x0004'
  BAD_DATA: '0x0008'
  HEAD: '0x0010'
errors:
  BAD_MESSAGE: 1
  BAD_CONFIG: 2
  BAD_BLOCK: 3
  OUT_OF_RANGE: 4
  NO_JOB: 5
  OVERRUN: 6
  VERSION: 7
  BAD_TILE: 8
status_flags:
  NAK: '0x01'
  RESET: '0x02'   # 1.1 reset notice: the board resets after this STATUS (its final last_fired); optional, no negotiation; hosts that do not know it ignore it
line_codes:
  REPEAT: '0x00-0x3F: previous line again (H&0x3F)+1 times'
  ZERO: '0x40-0x7F: (H&0x3F)+1 empty lines'
  DELTA: '0x80: commands on a copy of the previous line, end 0x00'
  LITERAL: '0x81: commands on an empty line, end 0x00'
  reserved: 0x82-0xFF
  command: C = skip<<4 | copy; 15 = escape, value = 15 + ext bytes (each 255 continues); skip ext first, then copy ext, then
    copy literal bytes; C=0x00 ends the line
  host_emits: 'ZERO and REPEAT of 1..64 lines, DELTA, LITERAL; DELTA only when shorter than LITERAL (a tie is LITERAL);
    1-byte gaps copied, wider gaps skipped; blocks cut at the largest line count whose charge (Z/R lines 1 byte, first
    line as LITERAL) fits max_payload - 12 = 4084 bytes, at most 2048 lines (PROTOCOL.md 6, Host encoder)'
messages:
- id: '0x01'
  name: Hello
  direction: host->driver
  sequenced: false
  size: 8
  fields:
  - name: version_major
    type: u8
    offset: 0
  - name: version_minor
    type: u8
    offset: 1
  - name: max_payload
    type: u16
    offset: 2
  - name: nonce
    type: u32
    offset: 4
  doc: start/restart a session; driver answers HelloReply (never resets the sequence); max_payload >= 64 = the largest
    payload the driver may send to this host (Error text and firmware name are cut to fit); less is a bad message
- id: '0x02'
  name: Configure
  direction: host->driver
  sequenced: true
  size: 20
  fields:
  - name: job_id
    type: u32
    offset: 0
  - name: first_line
    type: i32
    offset: 4
  - name: last_line
    type: i32
    offset: 8
  - name: lines_per_rev
    type: u32
    offset: 12
  - name: nozzles
    type: u16
    offset: 16
  - name: bits_per_pixel
    type: u8
    offset: 18
  - name: reserved
    type: u8
    offset: 19
  doc: 'set up a job: flush the buffer, clear faults, last_fired=first_line-1, stop_line=last_line, state ACTIVE; 1.1: codec
    2 needs the driver to hold tile tile_id (READY, same nozzles and bpp), else BAD_CONFIG'
  extension:
    since: '1.1'
    size: 28
    doc: sent only when codec != 1 or tile_id != 0; bytes 21-23 zero; a 1.0 driver refuses the 28-byte form (BAD_MESSAGE);
      absent = codec 1, no tile; codec 1 with tile_id 0 in 28 bytes = bad message; codec 1 with tile_id != 0 = a valid
      codec-1 job (tile_id not checked); codec not 1 or 2 = BAD_CONFIG
    fields:
    - name: codec
      type: u8
      offset: 20
    - name: tile_id
      type: u32
      offset: 24
- id: '0x03'
  name: LineBlock
  direction: host->driver
  sequenced: true
  size: 12
  fields:
  - name: first_line
    type: i32
    offset: 0
  - name: count
    type: u16
    offset: 4
  - name: nozzles
    type: u16
    offset: 6
  - name: bits_per_pixel
    type: u8
    offset: 8
  - name: codec
    type: u8
    offset: 9
  - name: reserved
    type: u16
    offset: 10
  doc: count consecutive absolute lines from first_line, self-contained; codec 1 = DRLE drop levels, codec 2 (1.1) = coverage
    runs on the tile; any other codec = Error BAD_BLOCK; credit cost = the whole payload (12-byte header + codes), not
    the frame's 16 framing bytes
  tail:
    name: data
    type: bytes
    offset: 12
- id: '0x04'
  name: StopAt
  direction: host->driver
  sequenced: true
  size: 4
  fields:
  - name: line
    type: i32
    offset: 0
  doc: fire up to and including line, then nothing (pause); state STOPPED once passed
- id: '0x05'
  name: Abort
  direction: host->driver
  sequenced: false
  size: 8
  fields:
  - name: job_id
    type: u32
    offset: 0
  - name: through_seq
    type: u16
    offset: 4
  - name: reserved
    type: u16
    offset: 6
  doc: 'act at once: stop firing, flush, state ABORTED; sequenced frames with expected <= seq < through_seq (exclusive:
    the host''s next unused seq) are acked in order but not executed, expected does not jump; job_id 0 = any job, another
    job_id than the configured job: Error NO_JOB, nothing changes'
- id: '0x06'
  name: Heartbeat
  direction: host->driver
  sequenced: false
  size: 4
  fields:
  - name: host_ms
    type: u32
    offset: 0
  doc: 'host alive; sent every 100 ms when nothing else was sent (1.2: every 500 ms while the 1.2 driver reports IDLE,
    DONE or ABORTED and nothing is unacked or waiting), 20 ms after the last frame while frames are unacked; 1.1: header
    ack = the host''s next seq (tail-loss probe: a driver whose expected is before it NAKs; 0 = no probe)'
- id: '0x07'
  name: TileBegin
  direction: host->driver
  sequenced: true
  size: 20
  fields:
  - name: tile_id
    type: u32
    offset: 0
  - name: period
    type: u32
    offset: 4
  - name: nozzles
    type: u16
    offset: 8
  - name: bits_per_pixel
    type: u8
    offset: 10
  - name: reserved
    type: u8
    offset: 11
  - name: total_bytes
    type: u32
    offset: 12
  - name: crc
    type: u32
    offset: 16
  doc: 'start uploading a drop tile: period rows x nozzles, packed as lines (total_bytes = period*W), crc = CRC-32 of the
    packed bytes; the held tile is dropped; BAD_TILE while a codec-2 job is ACTIVE/STOPPED or if it does not fit'
  since: '1.1'
- id: '0x08'
  name: TileData
  direction: host->driver
  sequenced: true
  size: 8
  fields:
  - name: tile_id
    type: u32
    offset: 0
  - name: offset
    type: u32
    offset: 4
  doc: packed tile bytes at offset, in order without gaps (offset = bytes received so far)
  since: '1.1'
  tail:
    name: data
    type: bytes
    offset: 8
- id: '0x09'
  name: TileEnd
  direction: host->driver
  sequenced: true
  size: 4
  fields:
  - name: tile_id
    type: u32
    offset: 0
  doc: 'upload complete: the driver checks size and CRC, holds the tile (READY) and answers TileStatus; else Error BAD_TILE
    and TileStatus NONE'
  since: '1.1'
- id: '0x81'
  name: HelloReply
  direction: driver->host
  sequenced: false
  size: 22
  fields:
  - name: version_major
    type: u8
    offset: 0
  - name: version_minor
    type: u8
    offset: 1
  - name: max_payload
    type: u16
    offset: 2
  - name: buffer_lines
    type: u32
    offset: 4
  - name: buffer_bytes
    type: u32
    offset: 8
  - name: max_nozzles
    type: u16
    offset: 12
  - name: bpp_mask
    type: u8
    offset: 14
  - name: codec_mask
    type: u8
    offset: 15
    doc: '1.1: bit c set = codec c supported (6 = codecs 1 and 2); 1.0 drivers send 0 = codec 1 only'
  - name: nonce
    type: u32
    offset: 16
  - name: next_seq
    type: u16
    offset: 20
  doc: driver identity (its own version), limits and the sequence number it expects next; a 1.1 driver answering a Hello of
    the same major and minor >= 1 sends TileStatus right after it; a Hello of another major gets HelloReply, then Error
    VERSION, no TileStatus
  tail:
    name: firmware
    type: utf8
    offset: 22
- id: '0x82'
  name: Status
  direction: driver->host
  sequenced: false
  size: 52
  fields:
  - name: state
    type: u8
    offset: 0
  - name: flags
    type: u8
    offset: 1
  - name: faults
    type: u16
    offset: 2
  - name: job_id
    type: u32
    offset: 4
  - name: last_fired
    type: i32
    offset: 8
  - name: next_line
    type: i32
    offset: 12
  - name: buffered_end
    type: i32
    offset: 16
  - name: stop_line
    type: i32
    offset: 20
  - name: encoder_line
    type: i32
    offset: 24
  - name: free_lines
    type: u32
    offset: 28
  - name: free_bytes
    type: u32
    offset: 32
  - name: underruns
    type: u32
    offset: 36
  - name: lines_fired
    type: u32
    offset: 40
  - name: crc_errors
    type: u32
    offset: 44
  - name: uptime_ms
    type: u32
    offset: 48
  doc: 'every 50 ms (1.2, last HELLO 1.2 or later: every 500 ms while IDLE, DONE or ABORTED), right after each poll that
    took, re-acked or NAKed sequenced frames, after HELLO and ABORT, and at once on a state change; header ack = next
    expected seq; flags bit0 NAK, bit1 RESET (1.1 reset notice)'
- id: '0x83'
  name: Error
  direction: driver->host
  sequenced: false
  size: 6
  fields:
  - name: code
    type: u16
    offset: 0
  - name: ref_seq
    type: u16
    offset: 2
  - name: ref_type
    type: u8
    offset: 4
  - name: reserved
    type: u8
    offset: 5
  doc: an intact frame was refused (the frame is still acked); ref_seq/ref_type name it
  tail:
    name: text
    type: utf8
    offset: 6
- id: '0x84'
  name: TileStatus
  direction: driver->host
  sequenced: false
  size: 24
  fields:
  - name: tile_id
    type: u32
    offset: 0
  - name: period
    type: u32
    offset: 4
  - name: nozzles
    type: u16
    offset: 8
  - name: bits_per_pixel
    type: u8
    offset: 10
  - name: tile_state
    type: u8
    offset: 11
  - name: received
    type: u32
    offset: 12
  - name: total_bytes
    type: u32
    offset: 16
  - name: capacity
    type: u32
    offset: 20
  doc: the tile the driver holds (tile_state READY) or loads; after HelloReply to a 1.1 host and after every TileEnd; capacity
    = largest packed tile in bytes
  since: '1.1'
tile_states:
  NONE: 0
  LOADING: 1
  READY: 2
codec2_line_codes:
  REPEAT: '0x00-0x3F: previous line''s coverage runs again (H&0x3F)+1 times'
  ZERO: '0x40-0x7F: (H&0x3F)+1 lines without coverage'
  DELTA: '0x80: one run byte per run of the previous line: dstart<<4 | dstop (4-bit two''s complement, -7..7); 0x88 = escape:
    zigzag uvarint dstart, zigzag uvarint dstop follow; other bytes with a nibble 0x8: reserved'
  LITERAL: '0x81: uvarint run count, then per run uvarint gap (start - previous stop, first from 0), uvarint length (>= 1)'
  reserved: 0x82-0xFF
  uvarint: LEB128, 7 bits per byte, LSB group first, bit 7 = more; at most 3 bytes
  levels: level[A][j] = tile[A mod P][j] if nozzle j is in a run of absolute line A, else 0 (floor modulo)
