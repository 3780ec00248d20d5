"""Command-line front end (filled in below)."""

def main(argv):
    return 0
