#!/usr/bin/env python3
"""Hostile-but-realistic inputs to the `wtao` binary, by class (issue 12), each judged clean or not.

    python3 bench/hostile.py [path/to/wtao] [--class=N]   # default: target/release/wtao

A case is clean when wtao does what the class asks: a refusal exits 2 with one `error:` line that
names the flag or key (and no panic); an output case leaves links, devices and the previous report
as they were; a warning case warns. Prints one line per case and a table of clean cases per class.
Runs as any user; the device cases need root (mknod) and are skipped otherwise.
"""
import json, os, shutil, signal, stat, subprocess, sys, tempfile, time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ARGS = [a for a in sys.argv[1:] if not a.startswith("--class=")]
ONLY = {int(a.split("=")[1]) for a in sys.argv[1:] if a.startswith("--class=")}
WTAO = os.path.abspath(ARGS[0]) if ARGS else os.path.join(ROOT, "target/release/wtao")
SMALL = os.path.join(ROOT, "crates/wtao-cli/tests/data/small.toml")
TMP = tempfile.mkdtemp(prefix="wtao-hostile-")
CASES = []


def case(cls, name):
    def wrap(f):
        CASES.append((cls, name, f))
        return f
    return wrap


def run(*args, timeout=120, **kw):
    try:
        p = subprocess.run([WTAO, *args], capture_output=True, text=True, timeout=timeout, cwd=TMP, **kw)
        return p.returncode, p.stdout, p.stderr
    except subprocess.TimeoutExpired:
        return "timeout", "", ""


def refused(r, *names):
    rc, out, err = r
    return (rc == 2 and "panicked" not in err and err.count("error:") == 1
            and all(n in err for n in names))


def fresh(name):
    d = os.path.join(TMP, name)
    shutil.rmtree(d, ignore_errors=True)
    os.makedirs(d)
    return d


def toml_with(*pairs):
    text = open(SMALL).read()
    for old, new in pairs:
        assert old in text, old
        text = text.replace(old, new, 1)
    path = os.path.join(TMP, f"cfg{len(os.listdir(TMP))}.toml")
    open(path, "w").write(text)
    return path


STEP = ["step-response", "--frames", "20"]
LIVE = ["--wfs", "hostile-wfs", "--tweeter", "hostile-t", "--woofer", "hostile-w", "--frames", "1",
        "--timeout-ms", "10", "--name", "hostile"]

# 1. Output paths: links, devices, FIFOs and unwritable folders.
@case(1, "--csv through a symlink to a file keeps the link")
def _():
    d = fresh("link")
    open(f"{d}/real.csv", "w").write("old")
    os.symlink("real.csv", f"{d}/link.csv")
    rc, _, _ = run(*STEP, "--csv", f"{d}/link.csv")
    return rc == 0 and os.path.islink(f"{d}/link.csv") and open(f"{d}/real.csv").read().startswith("k,")

@case(1, "--plot through a symlink keeps the link")
def _():
    d = fresh("plotlink")
    os.symlink("real.png", f"{d}/p.png")
    rc, _, _ = run(*STEP, "--csv", f"{d}/a.csv", "--plot", f"{d}/p.png")
    return rc == 0 and os.path.islink(f"{d}/p.png") and os.path.getsize(f"{d}/real.png") > 0

@case(1, "phase-screen --out through a symlink keeps the link")
def _():
    d = fresh("fitslink")
    os.symlink("real.fits", f"{d}/s.fits")
    rc, _, _ = run("phase-screen", "--size", "32", "--pixel-scale", "0.05", "--r0", "0.1", "--out", f"{d}/s.fits")
    return rc == 0 and os.path.islink(f"{d}/s.fits") and os.path.getsize(f"{d}/real.fits") > 0

@case(1, "--csv to a link to /dev/null leaves /dev/null a device")
def _():
    d = fresh("null")
    os.symlink("/dev/null", f"{d}/null")
    rc, _, _ = run(*STEP, "--csv", f"{d}/null")
    return rc == 0 and os.path.islink(f"{d}/null") and stat.S_ISCHR(os.stat("/dev/null").st_mode)

def device(d):
    if os.geteuid() != 0:
        return None
    os.mknod(f"{d}/dev", 0o666 | stat.S_IFCHR, os.makedev(1, 3))  # a private /dev/null
    return f"{d}/dev"

@case(1, "--csv to a character device writes through it")
def _():
    d = fresh("chr")
    dev = device(d)
    if dev is None:
        return "skip"
    rc, _, _ = run(*STEP, "--csv", dev)
    return rc == 0 and stat.S_ISCHR(os.lstat(dev).st_mode)

@case(1, "phase-screen --out to a character device writes through it")
def _():
    d = fresh("chr2")
    dev = device(d)
    if dev is None:
        return "skip"
    rc, _, _ = run("phase-screen", "--size", "32", "--pixel-scale", "0.05", "--r0", "0.1", "--out", dev)
    return rc == 0 and stat.S_ISCHR(os.lstat(dev).st_mode)

@case(1, "--csv to a FIFO with a reader stays a FIFO and delivers")
def _():
    d = fresh("fifo")
    os.mkfifo(f"{d}/f")
    reader = subprocess.Popen(["cat", f"{d}/f"], stdout=subprocess.PIPE, text=True)
    rc, _, _ = run(*STEP, "--csv", f"{d}/f")
    got = reader.communicate(timeout=30)[0]
    return rc == 0 and stat.S_ISFIFO(os.lstat(f"{d}/f").st_mode) and got.startswith("k,")

@case(1, "--csv through a dangling symlink creates its target")
def _():
    d = fresh("dangle")
    os.symlink("made.csv", f"{d}/l.csv")
    rc, _, _ = run(*STEP, "--csv", f"{d}/l.csv")
    return rc == 0 and os.path.islink(f"{d}/l.csv") and os.path.exists(f"{d}/made.csv")

@case(1, "--csv in a folder that takes no files is refused before work")
def _():
    return refused(run(*STEP, "--csv", "/proc/wtao.csv"), "--csv")

@case(1, "--plot in a folder that takes no files is refused before work")
def _():
    d = fresh("plotproc")
    r = run(*STEP, "--csv", f"{d}/a.csv", "--plot", "/proc/wtao.png")
    return refused(r, "--plot") and not os.path.exists(f"{d}/a.csv")

@case(1, "simulate --out under /proc is refused before work")
def _():
    return refused(run("simulate", "--config", SMALL, "--frames", "50", "--out", "/proc/wtao-report"), "--out")

@case(1, "design --out to a folder is refused")
def _():
    return refused(run("design", "--config", SMALL, "--out", TMP), "--out")

@case(1, "--csv to a socket is refused")
def _():
    import socket
    d = fresh("sock")
    s = socket.socket(socket.AF_UNIX)
    s.bind(f"{d}/s")
    r = run(*STEP, "--csv", f"{d}/s")
    s.close()
    return refused(r, "--csv")

# 2. The report folder: whole or not at all.
def report(d, *extra, **kw):
    return run("simulate", "--config", SMALL, "--frames", "300", "--out", d, *extra, **kw)

def snapshot(d):
    return {f: open(os.path.join(d, f), "rb").read() for f in sorted(os.listdir(d))}

@case(2, "a second run replaces the report whole (no file of the first left)")
def _():
    d = os.path.join(fresh("rep1"), "r")
    report(d)
    open(f"{d}/extra.png", "w").write("")
    rc, _, _ = report(d, "--seed", "2")
    return rc == 0 and not os.path.exists(f"{d}/extra.png")

@case(2, "Ctrl-C before statistics leaves the previous report intact, no hidden files")
def _():
    base = fresh("rep2")
    d = os.path.join(base, "r")
    report(d)
    before = snapshot(d)
    p = subprocess.Popen([WTAO, "simulate", "--config", SMALL, "--frames", "100000", "--out", d],
                         stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    time.sleep(0.3)
    p.send_signal(signal.SIGINT)
    p.communicate(timeout=60)
    return snapshot(d) == before and os.listdir(base) == ["r"]

@case(2, "Ctrl-C after statistics writes a report that says interrupted")
def _():
    base = fresh("rep3")
    d = os.path.join(base, "r")
    p = subprocess.Popen([WTAO, "simulate", "--config", SMALL, "--frames", "1000000", "--out", d],
                         stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    time.sleep(8)
    p.send_signal(signal.SIGINT)
    p.communicate(timeout=60)
    try:
        s = json.load(open(f"{d}/summary.json"))
    except Exception:
        return False
    return s.get("interrupted") is True and os.listdir(base) == ["r"]

@case(2, "a full disk mid-report leaves the previous report intact")
def _():
    if os.geteuid() != 0:
        return "skip"
    base = fresh("rep4")
    mnt = os.path.join(base, "small")
    os.makedirs(mnt)
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", mnt]).returncode != 0:
        return "skip"
    try:
        d = os.path.join(mnt, "r")
        rc, _, _ = report(d)
        if rc != 0:
            return "skip"
        before = snapshot(d)
        rc, _, err = run("simulate", "--config", SMALL, "--frames", "3000", "--out", d)
        return rc == 1 and snapshot(d) == before and os.listdir(mnt) == ["r"]
    finally:
        subprocess.run(["umount", mnt])

@case(2, "--out at a folder of other files is refused, nothing deleted")
def _():
    d = fresh("rep5")
    open(f"{d}/thesis.tex", "w").write("keep")
    r = report(d)
    return refused(r, "--out") and open(f"{d}/thesis.tex").read() == "keep"

@case(2, "--frames shorter than the settling window says so")
def _():
    rc, out, err = run("simulate", "--preset", "shaneao", "--frames", "300", "--out", fresh("rep6") + "/r")
    return rc == 0 and "settle" in err

# 3. Flags that must not be ignored, numbers that must not mislead.
@case(3, "stability --preset shaneao --gain 3 applies the gain")
def _():
    rc, out, err = run("stability", "--preset", "shaneao-8x", "--gain", "3", "--json", timeout=600)
    try:
        v = json.loads(out)
    except Exception:
        return False
    return rc == 0 and "3" in json.dumps(v) and v.get("stable") is False

@case(3, "transfer on an unstable loop warns and gives no bandwidth")
def _():
    rc, out, err = run("transfer", "--gain", "3.5", "--csv", f"{TMP}/t.csv")
    return rc == 0 and "unstable" in err and "rejection bandwidth: none" in out

@case(3, "a design with more modes than slopes is refused naming the key")
def _():
    cfg = toml_with()
    open(cfg, "a").write("\n[modes.tweeter]\ncount = 140\n")
    return refused(run("design", "--config", cfg, "--out", f"{TMP}/d.fits"), "modes.tweeter.count")

# 4. Unbounded sizes.
@case(4, "step-response --frames 10^15")
def _():
    return refused(run("step-response", "--frames", "1000000000000000", "--csv", f"{TMP}/s.csv", timeout=30), "--frames")

@case(4, "transfer --points 10^12")
def _():
    return refused(run("transfer", "--points", "1000000000000", "--csv", f"{TMP}/t.csv", timeout=30), "--points")

@case(4, "stability-map 10^5 × 10^5")
def _():
    return refused(run("stability-map", "--x", "gain:0:1:100000", "--y", "alpha:0:0.9:100000", "--csv", f"{TMP}/m.csv", timeout=30), "--x")

@case(4, "stability-map 2000 × 2000 grid")
def _():
    return refused(run("stability-map", "--x", "gain:0:1:2000", "--y", "alpha:0:0.9:2000", "--csv", f"{TMP}/m.csv", timeout=30), "--x")

@case(4, "modes --count 100000 refused at once")
def _():
    return refused(run("modes", "--basis", "natural", "--mirror", "woofer", "--config", SMALL, "--count", "100000", "--out", f"{TMP}/m.fits", timeout=30), "--count")

@case(4, "modes --count 10^19 (overflow)")
def _():
    return refused(run("modes", "--basis", "kl", "--mirror", "tweeter", "--config", SMALL, "--count", "10000000000000000000", "--out", f"{TMP}/m.fits", timeout=30), "--count")

@case(4, "a 2 GB config file is refused before reading")
def _():
    p = os.path.join(TMP, "big.toml")
    with open(p, "wb") as f:
        f.truncate(2 << 30)
    r = run("stability", "--config", p, timeout=30)
    os.remove(p)
    return refused(r, "big.toml")

@case(4, "simulate --frames 10^12 refused up front")
def _():
    return refused(run("simulate", "--config", SMALL, "--frames", "1000000000000", "--out", fresh("big") + "/r", timeout=60), "--frames")

# 5. Non-finite results from finite inputs.
@case(5, "simulate --r0 1e-300")
def _():
    r = run("simulate", "--config", SMALL, "--frames", "200", "--r0", "1e-300", "--json", "--out", fresh("nf1") + "/r")
    return refused(r, "r0")

@case(5, "simulate --wind 1e300")
def _():
    r = run("simulate", "--config", SMALL, "--frames", "200", "--wind", "1e300", "--json", "--out", fresh("nf2") + "/r")
    return refused(r, "wind")

@case(5, "sensor.slope_noise_rad = 1e300")
def _():
    cfg = toml_with(("[sensor]\n", "[sensor]\nslope_noise_rad = 1e300\n"))
    return refused(run("simulate", "--config", cfg, "--frames", "200", "--out", fresh("nf3") + "/r"), "slope_noise_rad")

@case(5, "lenslets pixel scale 1e-30 arcsec")
def _():
    cfg = toml_with(("[sensor]\n", "[sensor]\n[sensor.lenslets]\npixel_scale_arcsec = 1e-30\n"))
    return refused(run("simulate", "--config", cfg, "--frames", "200", "--out", fresh("nf4") + "/r"), "pixel_scale_arcsec")

@case(5, "lenslets pixel scale 1e30 arcsec")
def _():
    cfg = toml_with(("[sensor]\n", "[sensor]\n[sensor.lenslets]\npixel_scale_arcsec = 1e30\n"))
    return refused(run("simulate", "--config", cfg, "--frames", "200", "--out", fresh("nf5") + "/r"), "pixel_scale_arcsec")

@case(5, "an unstable loop's simulation says it diverged")
def _():
    d = fresh("div") + "/r"
    rc, out, err = run("simulate", "--config", SMALL, "--frames", "400", "--gain", "2.5", "--out", d)
    try:
        s = json.load(open(f"{d}/summary.json"))
    except Exception:
        return False
    return "diverged" in err and isinstance(s.get("diverged"), dict)

@case(5, "no NaN in any output file of a good run")
def _():
    d = fresh("nan") + "/r"
    run("simulate", "--config", SMALL, "--frames", "300", "--out", d)
    text = open(f"{d}/summary.json").read() + open(f"{d}/frames.csv").read()
    return "NaN" not in text and "nan" not in text.lower().replace("nanc", "")

# 6. Errors that name the right thing.
@case(6, "missing config file exits 2")
def _():
    return refused(run("stability", "--config", f"{TMP}/nope.toml"), "nope.toml")

@case(6, "invalid UTF-8 in a config names the position")
def _():
    p = os.path.join(TMP, "bad-utf8.toml")
    open(p, "wb").write(open(SMALL, "rb").read().replace(b"small test", b"sm\xffall"))
    return refused(run("stability", "--config", p), "line ", "column ")

@case(6, "--gain -inf is refused as a value, not an unknown argument")
def _():
    rc, out, err = run("stability", "--gain", "-inf")
    return refused((rc, out, err), "--gain") and "unexpected argument" not in err

@case(6, "--magnitude 80 names --magnitude and its range")
def _():
    return refused(run("simulate", "--config", SMALL, "--frames", "200", "--magnitude", "80", "--out", fresh("mag") + "/r"), "magnitude")

@case(6, "--r0 -1 is refused as a value")
def _():
    r = run("simulate", "--config", SMALL, "--r0", "-1", "--out", fresh("r0") + "/r")
    return refused(r, "r0") and "unexpected argument" not in r[2]

def design_file():
    path = os.path.join(TMP, "small-design.fits")
    if not os.path.exists(path):
        run("design", "--config", SMALL, "--out", path, timeout=300)
    return open(path, "rb").read()

@case(6, "a corrupt FITS header card is not called truncated")
def _():
    b = bytearray(design_file())
    i = b.index(b"NAXIS1  =", 2880)
    b[i + 10:i + 30] = b"  'garbage'  ()()() "
    p = os.path.join(TMP, "corrupt.fits")
    open(p, "wb").write(b)
    rc, out, err = run("run", "--design", p, *LIVE)
    return rc == 2 and "truncated" not in err and "corrupt.fits" in err

@case(6, "a NaN in a design matrix names the file and the HDU")
def _():
    import struct
    b = bytearray(design_file())
    i = b.index(b"EXTNAME = 'RECON")
    start = (i // 2880 + 1) * 2880
    while b[start - 2880:start].find(b"END     ") < 0:
        start += 2880
    b[start:start + 8] = struct.pack(">d", float("nan"))
    p = os.path.join(TMP, "nan.fits")
    open(p, "wb").write(b)
    rc, out, err = run("run", "--design", p, *LIVE)
    return rc == 2 and "nan.fits" in err and "RECON" in err

@case(6, "a missing design file exits 2")
def _():
    return refused(run("run", "--design", f"{TMP}/none.fits", *LIVE), "none.fits")


def main():
    if not os.path.exists(WTAO):
        sys.exit(f"no wtao binary at {WTAO}: build it with cargo build --release -p wtao-cli")
    tally = {}
    for cls, name, f in CASES:
        if ONLY and cls not in ONLY:
            continue
        try:
            ok = f()
        except Exception as e:  # a case that cannot even run is not clean
            ok = False
            name += f" ({type(e).__name__}: {e})"
        if ok == "skip":
            print(f"  skip  {cls}  {name}")
            continue
        t = tally.setdefault(cls, [0, 0])
        t[0] += 1
        t[1] += bool(ok)
        print(f"  {'clean' if ok else 'NOT  '} {cls}  {name}", flush=True)
    print("\nclass  cases  clean")
    for cls in sorted(tally):
        print(f"  {cls}     {tally[cls][0]:>3}    {tally[cls][1]:>3}")
    shutil.rmtree(TMP, ignore_errors=True)


if __name__ == "__main__":
    main()
