"""driver_node: placeholder. The lifecycle IIO driver is not implemented yet (issue 6).

It exits with an error instead of pretending to drive hardware.
"""

import sys


def main(args=None):
    sys.exit('driver_node: the hardware driver is not implemented yet (see issue 6); '
             'use piezo_sim sim_node in its place')


if __name__ == '__main__':
    main()
