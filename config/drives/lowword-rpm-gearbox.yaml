# A vendor-style servo map (the layout many compact Modbus servo drives use): the monitor values
# are input registers in one contiguous block (one read per poll), the commands holding registers
# in another; 32-bit values LOW word first; velocity in 0.1 rpm of the motor, acceleration in
# rpm/s of the motor; a 10:1 gearbox between motor and lead screw; zeroing by writing a position
# preset (the drive sets its actual position to the value). See firmware_protocol/DRIVES.md.
name: lowword-rpm-gearbox
description: vendor-style map, input-register monitor block, low word first, 0.1 rpm, 10:1 gearbox
word_order: low_word_first
counts_per_rev: 10000          # 2500-line incremental encoder, x4 quadrature
gear_ratio: 10.0               # 10 motor revolutions per lead-screw turn
units:
  position: counts
  velocity: rpm
  velocity_scale: 0.1          # one LSB = 0.1 rpm (motor)
  acceleration: rpm_per_s      # one LSB = 1 rpm/s (motor)
limits:
  max_speed_rps: 4.0           # 2400 rpm at the motor
  max_accel_rps2: 10.0
  default_accel_rps2: 1.0
  quick_stop_decel_rps2: 10.0
  standstill_rps: 0.002
zero:
  method: preset
registers:
  # monitor block: input registers 0x0100.. (function code 4)
  statusword:              {address: 0x0100, object: 0x6041, type: input, data: u16}
  modes_display:           {address: 0x0101, object: 0x6061, type: input, data: i16}
  position_actual:         {address: 0x0102, object: 0x6064, type: input, data: i32}
  velocity_actual:         {address: 0x0104, object: 0x606C, type: input, data: i32}
  error_code:              {address: 0x0106, object: 0x603F, type: input, data: u16}
  following_error:         {address: 0x0108, object: 0x60F4, type: input, data: i32}
  # command block: holding registers 0x0300.. (function codes 3, 6, 16)
  controlword:             {address: 0x0300, object: 0x6040, data: u16}
  modes_of_operation:      {address: 0x0301, object: 0x6060, data: i16}
  target_velocity:         {address: 0x0302, object: 0x60FF, data: i32}
  profile_acceleration:    {address: 0x0304, object: 0x6083, data: u32}
  profile_deceleration:    {address: 0x0306, object: 0x6084, data: u32}
  quick_stop_deceleration: {address: 0x0308, object: 0x6085, data: u32}
  position_preset:         {address: 0x030A, object: 0x2000, data: i32}
