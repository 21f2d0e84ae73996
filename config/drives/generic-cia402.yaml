# Generic CiA 402 drive on Modbus: register address = CiA 402 object index (e.g. statusword
# 0x6041 = address 24641, mbpoll reference 24642). 32-bit values high word first.
# Position in encoder counts, velocity in counts/s. The ramp objects 0x6083, 0x6084 and 0x6085 sit
# at consecutive indices, so in a 1:1 map they cannot be 32-bit (each would overlap the next):
# they are 16-bit here, in 0.001 motor revolutions/s^2 (0..65.5 rev/s^2).
# See firmware_protocol/DRIVES.md.
name: generic-cia402
description: CiA 402 objects mapped 1:1 onto holding registers; 17-bit encoder, direct drive
word_order: high_word_first
counts_per_rev: 131072         # encoder counts per motor revolution
gear_ratio: 1.0                # motor revolutions per lead-screw turn (direct drive)
units:
  position: counts
  velocity: counts_per_s
  acceleration: rps2
  acceleration_scale: 0.001    # one LSB = 0.001 motor revolutions per s^2
limits:
  max_speed_rps: 5.0           # lead-screw turns per second
  max_accel_rps2: 20.0
  default_accel_rps2: 2.0
  quick_stop_decel_rps2: 20.0
  standstill_rps: 0.002
zero:
  method: homing               # homing mode 6 ...
  homing_method: 35            # ... method 35: the current position is home (+ home offset)
registers:
  error_code:              {address: 0x603F, data: u16}
  controlword:             {address: 0x6040, data: u16}
  statusword:              {address: 0x6041, data: u16}
  modes_of_operation:      {address: 0x6060, data: i16}
  modes_display:           {address: 0x6061, data: i16}
  position_actual:         {address: 0x6064, data: i32}
  velocity_actual:         {address: 0x606C, data: i32}
  home_offset:             {address: 0x607C, data: i32}
  profile_acceleration:    {address: 0x6083, data: u16}
  profile_deceleration:    {address: 0x6084, data: u16}
  quick_stop_deceleration: {address: 0x6085, data: u16}
  homing_method:           {address: 0x6098, data: i16}
  following_error:         {address: 0x60F4, data: i32}
  target_velocity:         {address: 0x60FF, data: i32}
