"""Praat TextGrid reader (estimation/textgrid.py): files written by Praat itself (parselmouth) in the
long and the short text format, ASCII/UTF-8 and UTF-16, read as Praat reads them."""

import pytest

from estimation.textgrid import decode, parse, read_textgrid
from render.errors import AvstimError

WORDS = [(0.0, 0.2, ""), (0.2, 0.5, "bin"), (0.5, 0.9, 'blüe "now"'), (0.9, 1.2, "")]


def _praat_textgrid(path, fmt, words=WORDS):
    """A TextGrid written by Praat (parselmouth): tiers words, phones (one interval), events (a point)."""
    parselmouth = pytest.importorskip("parselmouth")
    from parselmouth.praat import call

    tg = call("Create TextGrid", 0, 1.2, "words phones events", "events")
    for a, _, _ in words[1:]:
        call(tg, "Insert boundary", 1, a)
    for i, (_, _, text) in enumerate(words):
        call(tg, "Set interval text", 1, i + 1, text)
    call(tg, "Set interval text", 2, 1, "ə")
    call(tg, "Insert point", 3, 0.7, "click")
    tg.save(str(path), getattr(parselmouth.Data.FileFormat, fmt))
    return path


@pytest.mark.parametrize("fmt", ["TEXT", "SHORT_TEXT"])
@pytest.mark.parametrize("ascii_only", [False, True], ids=["utf16", "ascii"])
def test_praat_formats(tmp_path, fmt, ascii_only):
    words = [(a, b, t.replace("ü", "u")) for a, b, t in WORDS] if ascii_only else WORDS
    p = _praat_textgrid(tmp_path / "x.TextGrid", fmt, words)
    raw = p.read_bytes()
    if not ascii_only:
        assert raw.startswith(b"\xfe\xff")  # Praat writes non-ASCII text as UTF-16 (big-endian, with a BOM)
    tg = read_textgrid(p)
    assert (tg.xmin, tg.xmax) == (0.0, 1.2) and [t.name for t in tg.tiers] == ["words", "phones", "events"]
    w = tg.find("WORDS")
    assert w.kind == "interval" and list(w.items) == [(a, b, t) for a, b, t in words]
    labels, times = w.alignment()
    assert labels[0] == labels[-1] == "sil" and labels[2] == words[2][2] and times.shape == (4, 2)
    assert times[1].tolist() == [0.2, 0.5]
    ev = tg.find("events", kind="point")
    assert ev.items == ((0.7, 0.7, "click"),) and tg.find("events") is None
    if not ascii_only:
        assert tg.find("phones").items == ((0.0, 1.2, "ə"),)


@pytest.mark.parametrize("encoding, bom", [("utf-8", b""), ("utf-8", b"\xef\xbb\xbf"), ("utf-16-le", b"\xff\xfe"),
                                           ("utf-16-be", b"\xfe\xff"), ("utf-16-le", b""), ("utf-16-be", b"")])
def test_encodings(tmp_path, encoding, bom):
    """The same Praat long-format text in UTF-8 (with and without a BOM) and UTF-16 (LE/BE, with and without)."""
    text = decode(_praat_textgrid(tmp_path / "src.TextGrid", "TEXT").read_bytes())
    p = tmp_path / "x.TextGrid"
    p.write_bytes(bom + text.encode(encoding))
    assert read_textgrid(p).find("words").items[2] == (0.5, 0.9, 'blüe "now"')


def test_latin1_and_multiline_text(tmp_path):
    """Praat's old 'try ISO Latin-1' files, and a label holding a line break and a doubled quote."""
    src = ('File type = "ooTextFile"\nObject class = "TextGrid"\n\n0\n1\n<exists>\n1\n"IntervalTier"\n"w"\n0\n1\n'
           '1\n0\n1\n"caf\xe9 ""x""\nnext"\n')
    p = tmp_path / "x.TextGrid"
    p.write_bytes(src.encode("latin-1"))
    assert read_textgrid(p).tiers[0].items == ((0.0, 1.0, 'café "x"\nnext'),)


def test_no_tiers():
    tg = parse('File type = "ooTextFile"\nObject class = "TextGrid"\nxmin = 0\nxmax = 2\ntiers? <absent>\n')
    assert tg.tiers == () and tg.xmax == 2.0 and tg.find("words") is None


@pytest.mark.parametrize("mutate, match", [
    (lambda t: t[: t.index('"bin"')], r"x\.TextGrid: ends early, at tier 'words' interval 2 text"),
    (lambda t: t.replace('"TextGrid"', '"Sound"', 1), r"x\.TextGrid: file type 'ooTextFile', object class 'Sound'"),
    (lambda t: t.replace('"IntervalTier"', '"Tier"', 1), r"x\.TextGrid: tier 1 \('words'\) has class 'Tier'"),
    (lambda t: t.replace("xmax = 0.5", 'xmax = "a"', 1), r"x\.TextGrid: expected a number for interval xmax"),
])
def test_bad_textgrid(tmp_path, mutate, match):
    text = decode(_praat_textgrid(tmp_path / "src.TextGrid", "TEXT").read_bytes())
    p = tmp_path / "x.TextGrid"
    p.write_text(mutate(text), encoding="utf-8")
    with pytest.raises(AvstimError, match=match):
        read_textgrid(p)


def test_binary_and_missing(tmp_path):
    p = _praat_textgrid(tmp_path / "b.TextGrid", "BINARY")
    with pytest.raises(AvstimError, match=r"b\.TextGrid: a binary TextGrid; save it from Praat as a text file"):
        read_textgrid(p)
    with pytest.raises(AvstimError, match=r"none\.TextGrid: TextGrid not found"):
        read_textgrid(tmp_path / "none.TextGrid")
