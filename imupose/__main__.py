"""`imupose` console entry point and `python -m imupose`: huge pages for XLA's buffers, the compilation cache,
then the CLI."""

import sys


def console_main() -> int:
    from imupose.apps import hugepages  # lazy: nothing imported before the re-exec below

    hugepages.maybe_reexec()  # before JAX is imported: see imupose/apps/hugepages.py
    from imupose.apps import caches

    caches.use_compilation_cache()  # before JAX is imported: see imupose/apps/caches.py
    from imupose.apps import cli  # lazy: after the re-exec

    return cli.main()


if __name__ == "__main__":
    sys.exit(console_main())
