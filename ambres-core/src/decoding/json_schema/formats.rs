//! String `format`s as regexes over the string's content (the text between the quotes).
//!
//! Each is a documented subset of the format: every string it matches is valid for the format.

/// Years 0001–9999.
const YEAR: &str = "(?:000[1-9]|00[1-9][0-9]|0[1-9][0-9]{2}|[1-9][0-9]{3})";

/// Leap years 0004–9996 (divisible by 4, centuries only when divisible by 400).
const LEAP_YEAR: &str =
    "(?:[0-9]{2}(?:0[48]|[2468][048]|[13579][26])|(?:0[48]|[2468][048]|[13579][26])00)";

/// Days of a month, by month (leap days handled with [`LEAP_YEAR`]).
const MONTH_DAY: &str = concat!(
    "(?:(?:0[13578]|1[02])-(?:0[1-9]|[12][0-9]|3[01])|(?:0[469]|11)-(?:0[1-9]|[12][0-9]|30)",
    "|02-(?:0[1-9]|1[0-9]|2[0-8]))"
);

/// RFC 3339 `full-date` with real month lengths.
fn date() -> String {
    format!("(?:{YEAR}-{MONTH_DAY}|{LEAP_YEAR}-02-29)")
}

/// RFC 3339 `full-time` without leap seconds, upper-case `Z`, at most 9 fraction digits.
const TIME: &str = concat!(
    r"(?:[01][0-9]|2[0-3]):[0-5][0-9]:[0-5][0-9](?:\.[0-9]{1,9})?",
    "(?:Z|[+-](?:[01][0-9]|2[0-3]):[0-5][0-9])"
);

/// 8-4-4-4-12 hexadecimal digits.
const UUID: &str = "[0-9a-fA-F]{8}-[0-9a-fA-F]{4}-[0-9a-fA-F]{4}-[0-9a-fA-F]{4}-[0-9a-fA-F]{12}";

/// A dot-atom local part and two to four domain labels, the last alphabetic.
const EMAIL: &str = concat!(
    r"[A-Za-z0-9_+-]{1,32}(?:\.[A-Za-z0-9_+-]{1,15})?@",
    r"(?:[A-Za-z0-9](?:[A-Za-z0-9-]{0,20}[A-Za-z0-9])?\.){1,3}[A-Za-z]{2,12}"
);

/// A supported format: its content regex and the shortest and longest lengths (in characters) it matches.
pub(super) struct Format {
    pub regex: String,
    pub min_len: u64,
    pub max_len: u64,
}

/// The format `name`, when supported.
pub(super) fn format(name: &str) -> Option<Format> {
    let (regex, min_len, max_len) = match name {
        "date" => (date(), 10, 10),
        "time" => (TIME.to_string(), 9, 24),
        "date-time" => (format!("{}T{TIME}", date()), 20, 35),
        "uuid" => (UUID.to_string(), 36, 36),
        "email" => (EMAIL.to_string(), 6, 130),
        _ => return None,
    };
    Some(Format {
        regex,
        min_len,
        max_len,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use regex_automata::meta::Regex;

    fn full(name: &str) -> Regex {
        Regex::new(&format!("^(?:{})$", format(name).unwrap().regex)).unwrap()
    }

    #[test]
    fn dates_know_month_lengths_and_leap_years() {
        let date = full("date");
        for yes in [
            "2024-02-29",
            "2000-02-29",
            "1999-12-31",
            "0001-01-01",
            "2023-04-30",
        ] {
            assert!(date.is_match(yes), "{yes}");
        }
        for no in [
            "1900-02-29",
            "2023-02-29",
            "2023-04-31",
            "0000-01-01",
            "2023-13-01",
            "2023-1-01",
            "2023-00-10",
        ] {
            assert!(!date.is_match(no), "{no}");
        }
    }

    #[test]
    fn times_and_date_times() {
        let time = full("time");
        for yes in ["23:59:59Z", "00:00:00.123+05:30", "12:30:00-08:00"] {
            assert!(time.is_match(yes), "{yes}");
        }
        for no in [
            "24:00:00Z",
            "12:60:00Z",
            "12:00:00",
            "23:59:60Z",
            "12:00:00+24:00",
        ] {
            assert!(!time.is_match(no), "{no}");
        }
        let dt = full("date-time");
        assert!(dt.is_match("2024-02-29T23:59:59.5Z"));
        assert!(!dt.is_match("2024-02-29 23:59:59Z"));
    }

    #[test]
    fn uuids_and_emails() {
        let uuid = full("uuid");
        assert!(uuid.is_match("123e4567-e89b-12d3-a456-426614174000"));
        assert!(!uuid.is_match("123e4567e89b12d3a456426614174000"));
        let email = full("email");
        for yes in ["a@b.cd", "first.last+tag@mail.example.org", "x_y@a-b.io"] {
            assert!(email.is_match(yes), "{yes}");
        }
        for no in ["a@b", "@b.cd", "a..b@c.de", "a@-b.cd", "a b@c.de", "a@b.c1"] {
            assert!(!email.is_match(no), "{no}");
        }
        assert!(format("hostname").is_none());
    }

    #[test]
    fn length_bounds_hold() {
        assert_eq!(
            "2024-02-29T23:59:59.123456789+05:30".chars().count() as u64,
            format("date-time").unwrap().max_len
        );
        assert_eq!("00:00:00Z".len() as u64, format("time").unwrap().min_len);
    }
}
