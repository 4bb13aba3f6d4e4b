"""Queries over a store's catalogue: AU combinations, subjects, frames, SQL.

AU filters are pushed down to the ``au_mask_lo``/``au_mask_hi`` bitmask
columns of ``sequences`` (bit ``n`` = code ``n``) and evaluated with
``pyarrow.compute`` over the whole column at once; intensity and laterality
filters go to the long ``au_codes`` table. Nothing loops over rows in
Python, so a query over a million sequences takes milliseconds.

SQL goes to DuckDB, with every catalogue table registered as a view over the
current version's Parquet file. DuckDB's list operators read::

    aus @> [1, 2]        -- aus contains 1 and 2   (list_has_all(aus, [1, 2]))
    [1, 2] <@ aus        -- the same: [1, 2] is contained by aus
    aus <@ [1, 2, 4]     -- every code of aus is in {1, 2, 4}
    aus && [4, 9]        -- aus shares a code with [4, 9] (list_has_any)

so ``<@`` is ``@>`` with its operands swapped.
"""
from __future__ import annotations

from typing import Iterable, Sequence

import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc

from .schema import MAX_MASK_CODE, au_mask
from ..errors import FacsParseError, ParameterError
from ..facs import INTENSITIES, LATERALITIES, ActionCode, as_combo

def parse_tokens(value, label: str = "codes") -> tuple[ActionCode, ...] | None:
    """The action codes of a FACS string (``"L4+12C"``), a number or a list,
    side and intensity letters kept; None stays None."""
    if value is None:
        return None
    if isinstance(value, (int,)) and not isinstance(value, bool):
        value = [value]
    try:
        tokens = as_combo(value).codes
    except FacsParseError as error:
        raise ParameterError(f"{label}: {error}") from None
    too_big = sorted({t.code for t in tokens if t.code > MAX_MASK_CODE})
    if too_big:
        raise ParameterError(f"{label}: codes {too_big} are above {MAX_MASK_CODE}")
    return tokens


def parse_codes(value, label: str = "codes") -> tuple[int, ...] | None:
    """Code numbers of a FACS string (``"1+2"``), a number or a list; None stays None."""
    tokens = parse_tokens(value, label)
    return None if tokens is None else tuple(sorted({t.code for t in tokens}))


def _decorated(tokens) -> bool:
    return any(t.laterality or t.intensity for t in tokens or ())


def parse_intensity(value) -> int | None:
    """``"C"`` or ``3`` -> 3 (A-E are 1-5); None stays None."""
    if value is None:
        return None
    if isinstance(value, str):
        letter = value.strip().upper()
        if len(letter) == 1 and letter in INTENSITIES:
            return INTENSITIES.index(letter) + 1
        if letter.isdigit():
            value = int(letter)
        else:
            raise ParameterError(f"min_intensity {value!r}: expected a letter A-E or 1-5")
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 5:
        raise ParameterError(f"min_intensity {value!r}: expected a letter A-E or 1-5")
    return value


def parse_laterality(value) -> str | None:
    """``"L"``/``"left"`` -> ``"L"`` (also R U T B A); None stays None."""
    if value is None:
        return None
    text = str(value).strip()
    if text.upper() in LATERALITIES:
        return text.upper()
    for letter, name in LATERALITIES.items():
        if text.lower() == name:
            return letter
    raise ParameterError(f"laterality {value!r}: expected one of "
                         f"{', '.join(LATERALITIES)} or {', '.join(LATERALITIES.values())}")


def _mask_scalars(codes: Sequence[int]) -> tuple[pa.Scalar, pa.Scalar]:
    lo, hi = au_mask(codes)
    return pa.scalar(lo, pa.uint64()), pa.scalar(hi, pa.uint64())


def au_mask_filter(sequences: pa.Table, *, all_of=None, any_of=None, none_of=None,
                   exactly=None) -> pa.ChunkedArray:
    """Boolean mask over ``sequences`` rows from the AU bitmask columns.

    Parameters
    ----------
    sequences : pyarrow.Table
        With ``au_mask_lo`` and ``au_mask_hi`` (uint64).
    all_of, any_of, none_of, exactly : FACS string, number or list, optional
        Every code / at least one code / no code / exactly these code
        numbers. Side and intensity letters are not in the bitmask:
        :func:`select_sequences` applies them from ``au_codes``.

    Returns
    -------
    pyarrow.ChunkedArray of bool, one per row.
    """
    lo, hi = sequences.column("au_mask_lo"), sequences.column("au_mask_hi")
    keep = None
    conditions = []
    zero = pa.scalar(0, pa.uint64())
    codes = parse_codes(all_of, "all_of")
    if codes is not None:
        m_lo, m_hi = _mask_scalars(codes)
        conditions.append(pc.and_(pc.equal(pc.bit_wise_and(lo, m_lo), m_lo),
                                  pc.equal(pc.bit_wise_and(hi, m_hi), m_hi)))
    codes = parse_codes(any_of, "any_of")
    if codes is not None:
        m_lo, m_hi = _mask_scalars(codes)
        conditions.append(pc.or_(pc.not_equal(pc.bit_wise_and(lo, m_lo), zero),
                                 pc.not_equal(pc.bit_wise_and(hi, m_hi), zero)))
    codes = parse_codes(none_of, "none_of")
    if codes is not None:
        m_lo, m_hi = _mask_scalars(codes)
        conditions.append(pc.and_(pc.equal(pc.bit_wise_and(lo, m_lo), zero),
                                  pc.equal(pc.bit_wise_and(hi, m_hi), zero)))
    codes = parse_codes(exactly, "exactly")
    if codes is not None:
        m_lo, m_hi = _mask_scalars(codes)
        conditions.append(pc.and_(pc.equal(lo, m_lo), pc.equal(hi, m_hi)))
    for condition in conditions:
        keep = condition if keep is None else pc.and_(keep, condition)
    if keep is None:
        return pa.chunked_array([pa.array([True] * sequences.num_rows, pa.bool_())])
    return keep


def _sequences_with(au_codes: pa.Table, codes: Sequence[int] | None, *,
                    min_level: int | None, laterality: str | None,
                    require_all: bool) -> pa.Array:
    """``sequence_id`` values with the asked codes at the asked intensity/laterality."""
    condition = None
    if codes:
        condition = pc.is_in(au_codes.column("code"), value_set=pa.array(codes, pa.int16()))
    if min_level is not None:
        c = pc.greater_equal(au_codes.column("intensity_level"), pa.scalar(min_level, pa.int8()))
        condition = c if condition is None else pc.and_(condition, c)
    if laterality is not None:
        c = pc.equal(au_codes.column("laterality"), laterality)
        condition = c if condition is None else pc.and_(condition, c)
    rows = au_codes if condition is None else au_codes.filter(condition)
    if require_all and codes:
        counts = rows.group_by("sequence_id").aggregate([("code", "count_distinct")])
        full = pc.equal(counts.column("code_count_distinct"), len(codes))
        return counts.filter(full).column("sequence_id").combine_chunks()
    return pc.unique(rows.column("sequence_id").combine_chunks())


def _sequences_matching(au_codes: pa.Table, token: ActionCode) -> pa.Array:
    """``sequence_id`` values coded with ``token``: its number, and its side
    and intensity exactly where it writes them (``L4`` is AU4 coded left,
    ``4D`` AU4 at intensity D on any side, ``4`` AU4 however coded)."""
    condition = pc.equal(au_codes.column("code"), pa.scalar(token.code, pa.int16()))
    if token.laterality:
        condition = pc.and_(condition, pc.equal(au_codes.column("laterality"), token.laterality))
    if token.intensity:
        condition = pc.and_(condition, pc.equal(au_codes.column("intensity"), token.intensity))
    return pc.unique(au_codes.filter(condition).column("sequence_id").combine_chunks())


def _mask_numbers(tokens: dict) -> dict:
    """The code numbers each FACS argument gives the bitmask filter.

    All of ``all_of`` and ``exactly`` (a decorated token needs its number
    too); only the plain tokens of ``none_of`` (none_of ``L4`` must keep
    R4 sequences); none of an ``any_of`` with a decorated token, whose
    union :func:`_token_filters` takes whole.
    """
    def plain(group):
        numbers = sorted({t.code for t in group if not (t.laterality or t.intensity)})
        return numbers or None

    def numbers(group):
        return sorted({t.code for t in group}) or None if group is not None else None

    return {"all_of": numbers(tokens["all_of"]), "exactly": numbers(tokens["exactly"]),
            "none_of": plain(tokens["none_of"] or ()),
            "any_of": None if _decorated(tokens["any_of"]) else numbers(tokens["any_of"])}


def _token_filters(store, sequences: pa.Table, keep, tokens: dict) -> pa.ChunkedArray:
    """``keep`` narrowed by the side and intensity letters of the FACS
    arguments (the bitmask has matched their numbers only)."""
    if not any(_decorated(t) for t in tokens.values()):
        return keep
    au_codes = store.arrow_table("au_codes")
    ids = sequences.column("sequence_id")

    def having(token):
        return pc.is_in(ids, value_set=_sequences_matching(au_codes, token))

    for token in (tokens["all_of"] or ()) + (tokens["exactly"] or ()):
        if token.laterality or token.intensity:
            keep = pc.and_(keep, having(token))
    for token in tokens["none_of"] or ():
        if token.laterality or token.intensity:
            keep = pc.and_(keep, pc.invert(having(token)))
    if _decorated(tokens["any_of"]):
        some = None
        for token in tokens["any_of"]:
            some = having(token) if some is None else pc.or_(some, having(token))
        keep = pc.and_(keep, some)
    return keep


def check_subjects(store, subject) -> list[str] | None:
    """``subject`` as a list of names the store holds, or a one-line error.

    A name matches exactly (subjects are case-sensitive folder names); an
    unknown one is an error naming the near matches, rather than a query
    that silently returns nothing.
    """
    if subject is None:
        return None
    names = [subject] if isinstance(subject, str) else [str(s) for s in subject]
    known = [str(s) for s in store.arrow_table("subjects").column("subject").to_pylist()]
    for name in names:
        if name not in known:
            raise ParameterError(f"subject {name!r}: not in this store; {_near(name, known)}")
    return names


def _near(name: str, known: list[str]) -> str:
    import difflib
    folded = {k.lower(): k for k in known}
    near = ([folded[name.lower()]] if name.lower() in folded else
            difflib.get_close_matches(name, known, n=3, cutoff=0.5))
    if near:
        return "did you mean " + " or ".join(repr(n) for n in near) + "?"
    shown = ", ".join(sorted(known)[:12]) + (", ..." if len(known) > 12 else "")
    return f"its subjects are {shown or 'none'}"


def select_sequences(store, *, all_of=None, any_of=None, none_of=None, exactly=None,
                     min_intensity=None, laterality=None, subject=None, expert=None,
                     min_frames=None, max_frames=None) -> pa.Table:
    """Rows of ``sequences`` matching every given filter.

    Parameters
    ----------
    store : Store
        Anything with ``arrow_table(name)``.
    all_of, any_of, none_of, exactly : FACS string (``"1+2"``), number or list
        The sequence codes all / at least one / none / exactly these codes.
        A token's side and intensity letters are matched exactly where it
        writes them: ``L4`` is AU4 coded left (not right, not both sides),
        ``4D`` is AU4 coded at intensity D, ``L4D`` both, and ``4`` is AU4
        whatever its side and intensity. ``exactly`` compares the set of
        code numbers, and each decorated token must match too.
    min_intensity : letter A-E or 1-5, optional
        The codes of ``all_of`` (each of them) and of ``any_of`` (at least
        one of them) must be coded at this intensity or higher; with neither
        given, some code of the sequence must be. Uncoded intensity is 0.
    laterality : L R U T B A (or ``"left"`` ...), optional
        Keep sequences with a code of this laterality among the asked codes
        (``all_of``, ``any_of``, ``exactly``), or among all codes if none asked.
    subject : str or list of str, optional
        Subject names, exactly as the catalogue spells them; an unknown
        name is a ``ParameterError`` naming the near matches.
    expert : bool, optional
        Keep FACS experts' (True) or non-experts' (False) sequences.
    min_frames, max_frames : int, optional
        Bounds on ``n_frames``, inclusive.

    Returns
    -------
    pyarrow.Table
        Matching rows, in ``sequence_id`` order of the catalogue.
    """
    sequences = store.arrow_table("sequences")
    tokens = {"all_of": parse_tokens(all_of, "all_of"), "any_of": parse_tokens(any_of, "any_of"),
              "none_of": parse_tokens(none_of, "none_of"),
              "exactly": parse_tokens(exactly, "exactly")}
    keep = au_mask_filter(sequences, **_mask_numbers(tokens))
    keep = _token_filters(store, sequences, keep, tokens)
    names = check_subjects(store, subject)
    if names is not None:
        keep = pc.and_(keep, pc.is_in(sequences.column("subject"),
                                      value_set=pa.array(names, pa.string())))
    if expert is not None:
        subjects = store.arrow_table("subjects")
        chosen = subjects.filter(pc.equal(pc.fill_null(subjects.column("facs_expert"), False),
                                          bool(expert))).column("subject")
        keep = pc.and_(keep, pc.is_in(sequences.column("subject"),
                                      value_set=chosen.combine_chunks()))
    if min_frames is not None:
        keep = pc.and_(keep, pc.greater_equal(sequences.column("n_frames"), int(min_frames)))
    if max_frames is not None:
        keep = pc.and_(keep, pc.less_equal(sequences.column("n_frames"), int(max_frames)))
    level = parse_intensity(min_intensity)
    side = parse_laterality(laterality)
    if level is not None or side is not None:
        au_codes = store.arrow_table("au_codes")
        all_codes = parse_codes(all_of, "all_of")
        any_codes = parse_codes(any_of, "any_of")
        if level is not None:
            if all_codes:
                ids = _sequences_with(au_codes, all_codes, min_level=level,
                                      laterality=None, require_all=True)
                keep = pc.and_(keep, pc.is_in(sequences.column("sequence_id"), value_set=ids))
            if any_codes:
                ids = _sequences_with(au_codes, any_codes, min_level=level,
                                      laterality=None, require_all=False)
                keep = pc.and_(keep, pc.is_in(sequences.column("sequence_id"), value_set=ids))
            if not all_codes and not any_codes:
                ids = _sequences_with(au_codes, None, min_level=level, laterality=None,
                                      require_all=False)
                keep = pc.and_(keep, pc.is_in(sequences.column("sequence_id"), value_set=ids))
        if side is not None:
            asked = sorted(set(all_codes or ()) | set(any_codes or ())
                           | set(parse_codes(exactly, "exactly") or ()))
            ids = _sequences_with(au_codes, asked or None, min_level=None, laterality=side,
                                  require_all=False)
            keep = pc.and_(keep, pc.is_in(sequences.column("sequence_id"), value_set=ids))
    return sequences.filter(keep)


def select_frames(store, *, peak_window: int | None = None, **filters) -> pa.Table:
    """Rows of ``frames`` of the sequences :func:`select_sequences` picks.

    Parameters
    ----------
    store : Store
    peak_window : int, optional
        Keep frames whose number is within ``peak_window`` of the sequence's
        ``peak_frame`` (so ``0`` keeps the peak alone); sequences without a
        known peak then contribute no frames.
    **filters
        Those of :func:`select_sequences`.

    Returns
    -------
    pyarrow.Table
        The ``frames`` columns plus ``subject``, ``combo`` and
        ``peak_frame``, ordered by ``sequence_id`` and ``frame``.
    """
    sequences = select_sequences(store, **filters).select(
        ["sequence_id", "subject", "combo", "peak_frame"])
    frames = store.arrow_table("frames")
    frames = frames.filter(pc.is_in(frames.column("sequence_id"),
                                    value_set=sequences.column("sequence_id").combine_chunks()))
    joined = frames.join(sequences, "sequence_id", join_type="inner")
    if peak_window is not None:
        if int(peak_window) < 0:
            raise ParameterError(f"peak_window must be >= 0, not {peak_window}")
        distance = pc.abs(pc.subtract(joined.column("frame"), joined.column("peak_frame")))
        joined = joined.filter(pc.fill_null(pc.less_equal(distance, int(peak_window)), False))
    return joined.sort_by([("sequence_id", "ascending"), ("frame", "ascending")])


def connect(store):
    """A DuckDB connection with each catalogue table as a view of its Parquet file."""
    import duckdb
    connection = duckdb.connect(":memory:")
    if not store.is_local:
        # DuckDB reads remote files through the store's own fsspec filesystem.
        connection.register_filesystem(store.fs)
    for name, url in store.table_paths().items():
        quoted = url.replace("'", "''")
        connection.execute(f"CREATE VIEW {name} AS SELECT * FROM read_parquet('{quoted}')")
    return connection


def sql(store, query: str) -> pd.DataFrame:
    """Run a DuckDB query over the store's current catalogue.

    Every table (``sequences``, ``au_codes``, ``frames``, ...) is a view
    named after it. For example::

        SELECT subject, count(*) AS n FROM sequences
        WHERE aus @> [1, 2] AND NOT list_has_any(aus, [4])
        GROUP BY subject ORDER BY subject

    Returns
    -------
    pandas.DataFrame
    """
    import duckdb
    connection = _cached_connection(store)
    try:
        return connection.execute(query).df()
    except duckdb.Error as error:
        raise ParameterError(f"SQL error: {error}") from None


def _cached_connection(store):
    # Views point at one catalogue version's files: reuse the connection
    # while the store reads that version (opening one costs tens of ms).
    cached = getattr(store, "_duckdb", None)
    if cached is not None and cached[0] == store.catalog_version:
        return cached[1]
    if cached is not None:
        cached[1].close()
    connection = connect(store)
    store._duckdb = (store.catalog_version, connection)
    return connection


def au_frequencies(store) -> pd.DataFrame:
    """How many sequences contain each code: the layout of the paper's Table 1.

    Returns
    -------
    pandas.DataFrame
        Columns ``au`` (code number), ``description`` (the paper's name
        where it has one, else the FACS 2002 name) and ``total``, one row per
        code that occurs, ascending.
    """
    from ..facs import vocabulary
    au_codes = store.arrow_table("au_codes")
    pairs = au_codes.select(["sequence_id", "code"]).group_by(["sequence_id", "code"]).aggregate([])
    counts = pairs.group_by("code").aggregate([("sequence_id", "count")]).to_pandas()
    counts = counts.rename(columns={"code": "au", "sequence_id_count": "total"})
    counts = counts.sort_values("au").reset_index(drop=True)
    vocab = vocabulary()
    names = vocab["d3dfacs_name"].where(vocab["d3dfacs_name"] != "", vocab["name"])
    counts["description"] = [str(names.get(int(code), "")) for code in counts["au"]]
    counts["au"] = counts["au"].astype(int)
    counts["total"] = counts["total"].astype(int)
    return counts[["au", "description", "total"]]
