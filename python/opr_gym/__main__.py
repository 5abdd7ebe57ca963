"""`python -m opr_gym spec ENV_ID` | `python -m opr_gym worker ...`"""

import sys


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: python -m opr_gym spec ENV_ID    (prints the spec OPR needs, as JSON)\n"
              "       python -m opr_gym worker --env ENV_ID --envs N --prefix P --service S --parent PID    (started by an OPR actor)")
        return 0 if argv else 2
    if argv[0] == "spec":
        if len(argv) != 2:
            print("usage: python -m opr_gym spec ENV_ID", file=sys.stderr)
            return 2
        from .spaces import UnsupportedSpace, spec_json
        from .worker import protocol_stdout

        out = protocol_stdout()
        try:
            print(spec_json(argv[1]), file=out)
        except UnsupportedSpace as e:
            print(f"gym:{argv[1]}: {e}", file=sys.stderr)
            return 3
        except Exception as e:  # gymnasium's own errors: unknown id, missing extras, ...
            print(f"gym:{argv[1]}: {type(e).__name__}: {e}", file=sys.stderr)
            return 3
        return 0
    if argv[0] == "worker":
        from .worker import main as worker_main

        return worker_main(argv[1:])
    print(f"unknown command {argv[0]!r} (spec, worker)", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
