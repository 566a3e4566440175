import sys

from jaxstab.cli.main import main

if __name__ == "__main__":
    sys.exit(main())
