"""The command line: every parser and handler; the domain modules never see argparse."""
