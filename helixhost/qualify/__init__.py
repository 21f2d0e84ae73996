"""Hardware qualification: ``helixhost check-driver URL`` (an inkjet driver board against
``firmware_protocol/PROTOCOL.md``, :mod:`helixhost.qualify.driver`)."""
