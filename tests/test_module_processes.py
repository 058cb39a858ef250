"""The suite's own runner (module_processes.py): a process per test module, ``own_process`` tests alone,
a crashed test failed and its module carried on in a new process."""

from pathlib import Path

TESTS = Path(__file__).resolve().parent


def test_modules_share_a_process_own_process_tests_do_not_and_a_crash_fails_one_test(pytester, monkeypatch):
    pytester.makeconftest('pytest_plugins = ["module_processes"]')
    pytester.makepyfile(test_one="""
        import os, signal
        import pytest

        PIDS = []

        def test_first():
            PIDS.append(os.getpid())
            open("first.pid", "w").write(str(os.getpid()))

        def test_second_shares_the_process():
            assert PIDS == [os.getpid()]

        def test_crashes():
            os.kill(os.getpid(), signal.SIGSEGV)

        def test_after_the_crash_runs_in_a_new_process():
            assert PIDS == []

        @pytest.mark.own_process
        def test_alone():
            assert PIDS == []
            PIDS.append(os.getpid())

        def test_after_an_own_process_test_again_fresh():
            assert PIDS == []
        """, test_two="""
        import os

        def test_another_module_in_another_process():
            assert open("first.pid").read() != str(os.getpid())
        """)
    monkeypatch.setenv("PYTHONPATH", str(TESTS))
    result = pytester.runpytest_subprocess("-p", "no:cacheprovider", "-p", "no:forked")
    result.assert_outcomes(passed=6, failed=1)
    result.stdout.fnmatch_lines(["*test_crashes*", "*the test's process died (signal SIGSEGV) while it ran*"])
