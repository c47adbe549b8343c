"""Sampler benchmark: the same as `s2m bench`; run `python benchmarks/bench_sampler.py --help`."""
import sys

from s2m_embedded.cli import main as cli_main


def main() -> int:
    return cli_main(["bench", *sys.argv[1:]])


if __name__ == "__main__":
    sys.exit(main())
