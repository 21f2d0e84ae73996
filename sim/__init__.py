"""helixsim: the simulated helix machine (lead-screw drive on Modbus TCP, inkjet driver on a serial link)."""
