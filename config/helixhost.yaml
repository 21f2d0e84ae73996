# helixhost daemon settings (shipped default). Copy to /etc/helixhost/helixhost.yaml and change what
# you need; keys left out take the values shown here. Unknown keys are refused at start, with the file
# and key named. Relative paths are relative to this file's folder, except log_file and
# print.record_dir, which are relative to server.data_dir.

server:
  host: 127.0.0.1          # interface to listen on; 127.0.0.1 = this PC only, 0.0.0.0 = every network
  port: 7126               # TCP port of the HTTP + WebSocket API and the dashboard (0 = any free port)
  # api_key: ...           # literal API key for X-Api-Key (at least 8 characters); prefer api_key_file
  # api_key_file: /etc/helixhost/api_key   # file with the key on its first line
  #                        # with neither set, a key is generated on first start into data_dir/api_key
  #                        # (mode 0600) and printed once to the log
  data_dir: ~/.local/share/helixhost   # jobs database, uploaded files, previews, log; $HELIXHOST_DATA_DIR
  #                        # or --data-dir override it (the systemd unit uses /var/lib/helixhost)
  upload_limit_mb: 200     # largest model or job file accepted by POST /api/files, in MiB
  log_file: helixhost.log  # rotating log file (relative to data_dir); empty = stdout only
  log_max_bytes: 5000000   # rotate the log file at this size, bytes
  log_backups: 5           # rotated log files kept (helixhost.log.1 ... .5)
  log_level: INFO          # DEBUG, INFO, WARNING or ERROR
  log_ring_lines: 2000     # log lines kept in memory for GET /api/logs and the WebSocket
  cors_origins: []         # browser origins allowed to call the API from other pages, e.g.
  #                        # ["http://192.168.1.20:8080"]; "*" allows any (the API key is still required)
  status_hz: 4             # WebSocket status messages per second (2 .. 50)
  control_timeout_s: 30    # longest an API call waits for the print engine to confirm start/pause/...
  # the event loop streams to the inkjet driver and polls the drive: at start the daemon asks for
  # SCHED_RR for its loop thread (its worker threads and processes keep normal scheduling), or else a
  # negative nice, and logs what it got (also in GET /api/version and /api/printer, "scheduling")
  scheduling: auto         # auto (rr, else nice, else normal) | rr | nice | off
  rt_priority: 10          # SCHED_RR priority (1 .. 99)
  nice: -5                 # niceness of the loop thread without SCHED_RR (-20 .. 0; needs root/CAP_SYS_NICE)
  loop_warn_ms: 100        # log "event loop blocked N ms" (once per burst) for a wake-up this late
  # access (issue 15): keys with roles are made with 'helixhost keys add NAME --role viewer|operator|admin';
  # the key above (or data_dir/api_key) is the admin key 'legacy'
  allow_key_in_url: false  # accept /websocket?api_key= (keys end up in access logs); the dashboard uses tokens
  # metrics_token: ...     # bearer token (>= 16 chars) a Prometheus scraper may use for GET /metrics only
  # tls_cert: /etc/helixhost/tls/cert.pem   # PEM certificate (chain) and key: serve HTTPS and WSS; without
  # tls_key: /etc/helixhost/tls/key.pem     # them, listening beyond 127.0.0.1 logs a NO TLS warning
  auth_max_failures: 5     # failed authentications per client address before it must wait (1 s, 2, 4, ...)
  auth_backoff_max_s: 300  # longest wait after repeated failures

machine:
  profile: helix-mini      # machine profile: a shipped name (helix-mini, helix-ref) or a .yaml path

inkjet:
  url: socket://127.0.0.1:7200   # inkjet driver link (pyserial URL): /dev/ttyACM0, socket://host:port
  baudrate: 3000000        # serial baud rate (ignored by socket:// links)

drive:
  url: tcp://127.0.0.1:5020      # lead-screw servo drive: tcp://host:port or rtu:///dev/ttyUSB1?baudrate=115200
  map: generic-cia402      # drive register map, config/drives/<map>.yaml
  device_id: 1             # Modbus device (unit) id of the drive
  poll_hz: 50              # drive status polls per second
  timeout_s: 0.5           # one Modbus request's response timeout, seconds (0.05 .. 2)
  max_failed_polls: 3      # failed status polls in a row that call the drive's link lost (1 .. 20)
  rtu_retries: 2           # rtu:// only: a command without a good answer is sent again (0 .. 5)
  #                        # why these values: firmware_protocol/DRIVES.md, "Timeouts and retries"

print:
  lookahead_revs: 3        # revolutions sliced and encoded ahead of the arm
  workers: 2               # worker processes for slicing and encoding
  sync_tolerance_lines: 8  # largest allowed gap between the driver's fired line and the drive position
  prefill_lines: 2000      # lines put into the driver's buffer before the arm starts
  accel_rps2: 0.5          # arm acceleration and deceleration, revolutions per second squared
  speed_margin: 0.8        # print at this fraction of the speed the host can sustain (0 .. 1]
  record_dir:              # if set, write every sent revolution as a PNG here (relative to data_dir)
  auto_resume: true        # after a crash or power loss, resume an interrupted print when it is safe
  auto_resume_after_s: 5   # a print paused by a link loss (or an underrun) resumes by itself once the
  #                        # link has been healthy this many seconds without a break (0 = off; 0 .. 3600)
  auto_resume_max: 3       # at most this many automatic resumes per job, each one in the job's history;
  #                        # after that a loss waits for the operator (0 = off; 0 .. 100)
  codec: auto              # line data on the link: auto = 2 when the driver supports it, else 1;
  #                        # 1 = drop levels (works with every driver, up to ~67 % of a 3 Mbaud link);
  #                        # 2 = coverage runs on the driver's drop tile (protocol 1.1, < 1.1 % of the
  #                        # link; the tile is uploaded once per machine profile, ~21 s on helix-ref)
  serial_pattern: "{machine}-{yyyymmdd}-{job}-{part:03d}"   # each part's serial (the build record, marks);
  #                        # fields: machine, yyyymmdd, yymmdd (the job's queue date, UTC), job, part, build
