"""Nothing the user produced is lost: no command writes over one of its inputs, every command checks where it
writes before it works, and the files it writes have the user's permissions (README, "Where kfcal writes")."""
import hashlib
import os
import stat
import sys
import tempfile
from pathlib import Path

import pytest

from conftest import one_line_error, run_cli
from kfcal.models.errors import KfcalError
from kfcal.outputs import check_outputs
from kfcal.sequences.simulate import EXAMPLE_FORMATS
from kfcal.sequences.writer import WriteError, atomic_open


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A real log, its sequence, a result calibrated from them, a [log] table, a checkpoint-like file."""
    d = tmp_path_factory.mktemp("outputs")
    run_cli("simulate", d, "--scheme", "24-position", "--static", "8", "--rate", "50", "--seed", "4")
    run_cli("calibrate", d / "log.csv", "--sequence", d / "sequence.toml", "-o", d / "result.json", "--quiet")
    (d / "format.toml").write_text(EXAMPLE_FORMATS["vendor"])
    (d / "ck.json").write_text('{"format": "kfcal-checkpoint"}\n')
    return d


def _digests(d):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(d.iterdir()) if p.is_file()}


def _cases():
    """(command line with {name} for the files, the output flag given an input, that input's file)."""
    cal = ["calibrate", "{log}", "--sequence", "{seq}", "--log-format", "{fmt}", "--prior", "{res}", "--follow",
           "--resume", "{ck}", "-o", "{d}/new.json", "--checkpoint", "{d}/new-ck.json", "--rerun-save", "{d}/new.rrd"]
    plan = ["plan", "{seq}", "--prior", "{res}", "--optimize", "-o", "{d}/new.toml", "--json", "{d}/new.json"]
    cases = [(cal, o, i) for o in ("-o", "--checkpoint", "--rerun-save")
             for i in ("{log}", "{seq}", "{fmt}", "{res}", "{ck}") if (o, i) != ("--checkpoint", "{ck}")]
    cases += [(["apply", "{res}", "{log}", "--log-format", "{fmt}", "-o", "{d}/new.csv"], "-o", i)
              for i in ("{res}", "{log}", "{fmt}")]
    cases += [(["export", "{res}", "-o", "{d}/new.json"], "-o", "{res}")]
    cases += [(plan, o, i) for o in ("-o", "--json") for i in ("{seq}", "{res}")]
    cases += [(["bench", "--startup-log", "{d}", "--json", "{d}/new.json"], "--json", i) for i in ("{log}", "{seq}")]
    return cases


@pytest.mark.parametrize("argv,flag,inp", _cases(), ids=lambda x: x if isinstance(x, str) else x[0])
def test_no_command_writes_over_its_input(files, argv, flag, inp):
    """Every command with each of its outputs set to each of its inputs: refused at once (exit 2, one line
    naming both), every file as it was."""
    d = files
    names = {"log": d / "log.csv", "seq": d / "sequence.toml", "fmt": d / "format.toml", "res": d / "result.json",
             "ck": d / "ck.json", "d": d}
    args = [a.format(**names) for a in argv]
    args[args.index(flag) + 1] = inp.format(**names)
    before = _digests(d)
    p = run_cli(*args, check=False)
    one_line_error(p, f"{flag} {inp.format(**names)}", "(the same file)", "never overwrites an input")
    assert _digests(d) == before


def test_links_and_folder_outputs_are_the_same_files(files, tmp_path):
    """A symbolic link and a hard link to an input are that input; an output folder's files are compared
    too; two outputs may not be one file; a file where a created folder should be is refused."""
    d = files
    (tmp_path / "soft.csv").symlink_to(d / "log.csv")
    os.link(d / "log.csv", tmp_path / "hard.csv")
    before = _digests(d)
    for out in ("soft.csv", "hard.csv"):
        p = run_cli("apply", d / "result.json", d / "log.csv", "-o", tmp_path / out, check=False)
        one_line_error(p, f"-o {tmp_path / out} is the log {d / 'log.csv'}")
    study = tmp_path / "study"
    study.mkdir()
    (study / "study.json").write_bytes((d / "sequence.toml").read_bytes())  # a sequence file named study.json
    p = run_cli("study", "tolerance", "--scheme", study / "study.json", "-o", study, check=False)
    one_line_error(p, f"-o {study / 'study.json'} is the --scheme {study / 'study.json'}")
    p = run_cli("study", "scheme", "--schemes", f"48-rotation,{d / 'sequence.toml'}", "-o", d / "sequence.toml",
                check=False)
    one_line_error(p, f"-o {d / 'sequence.toml'} is a file, not a folder")
    for cmd in ("simulate", "demo"):  # commands with no input: their folder is a file
        one_line_error(run_cli(cmd, d / "log.csv", check=False), f"OUT_DIR {d / 'log.csv'} is a file, not a folder")
    p = run_cli("calibrate", d / "log.csv", "--sequence", d / "sequence.toml", "-o", tmp_path / "r.json",
                "--rerun-save", tmp_path / "." / "r.json", check=False)
    one_line_error(p, f"--rerun-save {tmp_path / '.' / 'r.json'} is the -o {tmp_path / 'r.json'}")
    assert _digests(d) == before and not (tmp_path / "r.json").exists()


def test_a_checkpoint_may_replace_the_one_it_resumes(tmp_path):
    """--checkpoint over its --resume carries the run forward: allowed (and only that pair)."""
    ck = tmp_path / "ck.json"
    ck.write_text("{}")
    pairs = {("--checkpoint", "--resume")}
    check_outputs([("--resume", ck)], [("--checkpoint", ck)], supersedes=pairs)
    with pytest.raises(KfcalError, match="-o .* is the --resume"):
        check_outputs([("--resume", ck)], [("-o", ck)], supersedes=pairs)


@pytest.mark.parametrize("where,needle", [
    ("missing/result.json", "its folder {t}/missing does not exist"),
    ("folder", "is a folder"),
    ("file.txt/result.json", "{t}/file.txt is a file, not a folder"),
    ("/proc/result.json", "cannot write in /proc"),
])
def test_where_it_writes_is_checked_before_the_work(files, tmp_path, where, needle):
    """A missing folder, a folder as the output, a path under a file, a place nobody can create a file in
    (/proc: even root): exit 2 with one line before the log is read."""
    (tmp_path / "folder").mkdir()
    (tmp_path / "file.txt").write_text("the user's notes\n")
    out = where if where.startswith("/") else tmp_path / where
    p = run_cli("calibrate", files / "log.csv", "--sequence", files / "sequence.toml", "-o", out, check=False)
    one_line_error(p, f"-o {out}", needle.format(t=tmp_path))
    assert "reading" not in p.stdout  # refused before the work
    assert (tmp_path / "file.txt").read_text() == "the user's notes\n" and not list((tmp_path / "folder").iterdir())


def test_a_folder_the_user_cannot_write_in_is_refused(tmp_path):
    """By its permission bits.  Root passes them (os.access says yes everywhere), so as root the checks run
    in a child process that has become the unprivileged user nobody; otherwise the folder is made
    read-only for the user running the tests."""
    if os.geteuid() != 0:
        ro = tmp_path / "ro"
        ro.mkdir()
        (ro / "old.json").write_text("{}")
        ro.chmod(0o555)
        (ro / "old.json").chmod(0o444)
        try:
            with pytest.raises(KfcalError, match="cannot write in .*permission denied"):
                check_outputs([], [("-o", ro / "result.json")])
            with pytest.raises(KfcalError, match="permission denied .*read-only"):
                check_outputs([], [("-o", ro / "old.json")])
        finally:
            ro.chmod(0o755)
        return
    with tempfile.TemporaryDirectory() as top:  # /tmp's: others may look inside, not write
        os.chmod(top, 0o755)
        (Path(top) / "old.json").write_text("{}")
        targets = [Path(top) / "result.json", Path(top) / "old.json", tmp_path / "r.json"]  # tmp_path: in 0700
        r, w = os.pipe()
        pid = os.fork()
        if pid == 0:  # the child: nobody, then the checks; what each said goes back through the pipe
            try:
                os.setgid(65534)
                os.setuid(65534)
                said = []
                for t in targets:
                    try:
                        check_outputs([], [("-o", t)])
                        said.append("accepted")
                    except KfcalError as e:
                        said.append(str(e))
                os.write(w, "\n".join(said).encode())
            finally:
                os._exit(0)
        os.close(w)
        os.waitpid(pid, 0)
        said = os.read(r, 65536).decode().splitlines()
        os.close(r)
        assert len(said) == 3, said
        assert f"cannot write in {top} (permission denied)" in said[0], said
        assert "old.json: permission denied (the file is read-only or another user's" in said[1], said
        assert f"cannot write in {tmp_path} (permission denied)" in said[2], said
        check_outputs([], [("-o", t) for t in targets])  # root may write there


def test_atomic_writes_give_the_users_permissions(tmp_path):
    """A new file: 0666 less the umask (not mkstemp's 0600); a replaced file keeps its mode; a symbolic
    link keeps pointing at the file it names, which is replaced."""
    old = os.umask(0o027)
    try:
        with atomic_open(tmp_path / "a.json") as f:
            f.write("1")
        assert stat.S_IMODE(os.stat(tmp_path / "a.json").st_mode) == 0o640
        os.umask(0o002)
        with atomic_open(tmp_path / "b.json") as f:
            f.write("1")
        assert stat.S_IMODE(os.stat(tmp_path / "b.json").st_mode) == 0o664
        os.chmod(tmp_path / "a.json", 0o604)  # a mode the umask would not give
        with atomic_open(tmp_path / "a.json") as f:
            f.write("2")
        assert stat.S_IMODE(os.stat(tmp_path / "a.json").st_mode) == 0o604
        assert (tmp_path / "a.json").read_text() == "2"
        (tmp_path / "link.json").symlink_to("b.json")
        with atomic_open(tmp_path / "link.json") as f:
            f.write("3")
        assert (tmp_path / "link.json").is_symlink() and (tmp_path / "b.json").read_text() == "3"
        assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json", "b.json", "link.json"]  # no .part left
    finally:
        os.umask(old)


def test_the_cli_writes_files_others_may_read(files):
    """The result the fixture's calibrate wrote (in a process with the test's umask)."""
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(os.stat(files / "result.json").st_mode) == 0o666 & ~mask


def test_a_write_that_fails_is_one_line(tmp_path):
    """What the checks cannot foresee (a folder put where the file goes during the run): a WriteError, a
    KfcalError naming the file (one line, exit 2) and an OSError for callers that skip it; nothing left."""
    (tmp_path / "r.json").mkdir()
    with pytest.raises(WriteError, match="r.json: cannot write") as e:
        with atomic_open(tmp_path / "r.json") as f:
            f.write("x")
    assert isinstance(e.value, OSError) and "\n" not in str(e.value)
    with pytest.raises(WriteError, match="cannot write in"):
        with atomic_open(tmp_path / "none" / "r.json") as f:
            f.write("x")
    assert [p.name for p in tmp_path.iterdir()] == ["r.json"]


@pytest.mark.skipif(not os.path.exists("/dev/null"), reason="POSIX devices")
def test_a_device_is_written_into_not_replaced():
    """/dev/null as the output: written into (a plain open's behaviour), never replaced by a file."""
    check_outputs([], [("-o", "/dev/null")])
    with atomic_open("/dev/null") as f:
        f.write("discarded")
    assert stat.S_ISCHR(os.stat("/dev/null").st_mode) and sys.platform != "win32"
