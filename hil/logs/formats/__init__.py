"""One module per log format (python-can's ``io/`` layout): each has its reader, and its writer where hil writes it.

=========  ==============================================  =============================================
module     reads                                            writes (``hil export``)
=========  ==============================================  =============================================
base       :class:`LogReader`, the interface; the progress guard
candump    ``candump -L`` (vectorized, exact timestamps)    :class:`CandumpWriter` (as can-utils prints)
asc        Vector ASC via python-can's ``ASCReader``        :class:`AscWriter` (start time on a whole second)
trc        PEAK TRC via python-can's ``TRCReader``          :class:`TrcWriter` (TRC 2.1 with CAN FD, RTR)
blf        Vector BLF via python-can's ``BLFReader``        python-can's ``BLFWriter``
mcap       the rig's MCAP via :mod:`hil.mcaplog.reader`     (``hil log``)
=========  ==============================================  =============================================

:func:`hil.logs.readers.open_log` picks the module.
"""
