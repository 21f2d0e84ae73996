def main(argv=None):
    raise SystemExit("helixhost-sim: not built yet")
